//! The client half of the List calls' pagination (Google AIP-158): every
//! `List…Request` has `page_size` and `page_token`, every response
//! `next_page_token`, empty on the last page. [`all_pages`] follows the tokens
//! and gathers every entry.

use std::future::Future;

use tonic::{Response, Status};

use crate::v1 as pb;

/// A List request that can ask for a page.
pub trait PagedRequest {
    /// Asks for the page `token` names (empty: the first).
    fn set_page_token(&mut self, token: String);
}

/// One page of a List answer.
pub trait PagedResponse {
    /// What the list holds.
    type Item;
    /// The token of the next page; empty on the last.
    fn next_page_token(&self) -> &str;
    /// The page's entries.
    fn into_items(self) -> Vec<Self::Item>;
}

macro_rules! paged {
    ($request:ty, $response:ty, $item:ty, $field:ident) => {
        impl PagedRequest for $request {
            fn set_page_token(&mut self, token: String) {
                self.page_token = token;
            }
        }

        impl PagedResponse for $response {
            type Item = $item;
            fn next_page_token(&self) -> &str {
                &self.next_page_token
            }
            fn into_items(self) -> Vec<$item> {
                self.$field
            }
        }
    };
}

paged!(
    pb::ListRoundsRequest,
    pb::ListRoundsResponse,
    pb::Round,
    rounds
);
paged!(
    pb::ListWorkItemsRequest,
    pb::ListWorkItemsResponse,
    pb::WorkItem,
    items
);
paged!(
    pb::ListRobotsRequest,
    pb::ListRobotsResponse,
    pb::Robot,
    robots
);
paged!(
    pb::ListArtifactsRequest,
    pb::ListArtifactsResponse,
    pb::ArtifactInfo,
    artifacts
);
paged!(
    pb::ListEnrollmentKeysRequest,
    pb::ListEnrollmentKeysResponse,
    pb::EnrollmentKey,
    keys
);

/// Every entry of a list: calls `call` with `request` for the first page and
/// again with each `next_page_token` until the last page.
///
/// `call` gets its own copy of the request each time, e.g.
/// `|r| { let mut c = client.clone(); async move { c.list_robots(r).await } }`.
/// A server that hands back the token it was given is answered with
/// `INTERNAL` rather than followed forever.
pub async fn all_pages<Req, Resp, Call, Fut>(
    mut request: Req,
    mut call: Call,
) -> Result<Vec<Resp::Item>, Status>
where
    Req: PagedRequest + Clone,
    Resp: PagedResponse,
    Call: FnMut(Req) -> Fut,
    Fut: Future<Output = Result<Response<Resp>, Status>>,
{
    let mut items = Vec::new();
    let mut token = String::new();
    loop {
        request.set_page_token(token.clone());
        let page = call(request.clone()).await?.into_inner();
        let next = page.next_page_token().to_owned();
        items.extend(page.into_items());
        if next.is_empty() {
            return Ok(items);
        }
        if next == token {
            return Err(Status::internal(
                "the server answered a page with its own token",
            ));
        }
        token = next;
    }
}
