//! Pagination of the List calls (Google AIP-158): `page_size` and
//! `page_token` in, `next_page_token` out.
//!
//! A token names the list, the request's filter and the id of the last row
//! sent (lists are keyed by row id, see [`Page`]), hex-encoded. It carries no
//! secret and grants nothing: every page is still filtered by who asks.

use crate::error::{Error, Result};
use crate::store::Page;

/// Entries of a page when the request names no size.
pub const DEFAULT_PAGE_SIZE: usize = 100;

/// Most entries of a page; a larger `page_size` is lowered to it (AIP-158).
/// 1,000 of the largest entry (`ArtifactInfo`, about 150 bytes) stay far
/// under the 1 MiB message cap.
pub const MAX_PAGE_SIZE: usize = 1000;

/// Separates a token's parts; no list name or filter contains it.
const SEPARATOR: char = ';';

/// One List request's page: which list, under which filter, from where.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PageRequest {
    list: &'static str,
    filter: String,
    size: usize,
    after: Option<i64>,
}

impl PageRequest {
    /// Reads a request's `page_size` and `page_token`. `list` names the call
    /// and `filter` its other fields, so that a token is only good for the
    /// request that received it.
    pub fn parse(
        list: &'static str,
        filter: String,
        page_size: i32,
        page_token: &str,
    ) -> Result<Self> {
        let size = match usize::try_from(page_size) {
            Err(_) => {
                return Err(Error::InvalidArgument(format!(
                    "page_size {page_size} is negative"
                )));
            }
            Ok(0) => DEFAULT_PAGE_SIZE,
            Ok(size) => size.min(MAX_PAGE_SIZE),
        };
        let after = if page_token.is_empty() {
            None
        } else {
            Some(last_id(list, &filter, page_token)?)
        };
        Ok(Self {
            list,
            filter,
            size,
            after,
        })
    }

    /// What to ask the store for: one row more than the page holds, which
    /// tells whether another page follows.
    pub fn store_page(&self) -> Page {
        Page {
            after: self.after,
            limit: i64::try_from(self.size + 1).unwrap_or(i64::MAX),
        }
    }

    /// Cuts `rows` (fetched with [`Self::store_page`]) to the page and
    /// returns the next page's token, empty when this is the last page.
    pub fn finish<T>(&self, rows: &mut Vec<T>, id: impl Fn(&T) -> i64) -> String {
        if rows.len() <= self.size {
            return String::new();
        }
        rows.truncate(self.size);
        rows.last().map_or_else(String::new, |row| {
            hex::encode(format!(
                "{}{SEPARATOR}{}{SEPARATOR}{}",
                self.list,
                self.filter,
                id(row)
            ))
        })
    }
}

/// The last row id a token names, checked against the request it came with.
fn last_id(list: &str, filter: &str, token: &str) -> Result<i64> {
    let unreadable =
        || Error::InvalidArgument("page_token is not a token this server issued".into());
    let text = hex::decode(token)
        .ok()
        .and_then(|bytes| String::from_utf8(bytes).ok())
        .ok_or_else(unreadable)?;
    let mut parts = text.split(SEPARATOR);
    let (Some(token_list), Some(token_filter), Some(id), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(unreadable());
    };
    if token_list != list || token_filter != filter {
        return Err(Error::InvalidArgument(format!(
            "page_token belongs to another request (it continues {token_list} with \
             {token_filter:?}, this is {list} with {filter:?})"
        )));
    }
    id.parse().map_err(|_| unreadable())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(n: i64) -> Vec<i64> {
        (1..=n).collect()
    }

    /// Walks a list of `n` rows page by page as the handlers do.
    fn walk(n: i64, page_size: i32) -> Vec<Vec<i64>> {
        let mut pages = Vec::new();
        let mut token = String::new();
        loop {
            let request =
                PageRequest::parse("robots", String::new(), page_size, &token).expect("a page");
            let page = request.store_page();
            let mut rows: Vec<i64> = ids(n)
                .into_iter()
                .filter(|&id| page.after.is_none_or(|after| id > after))
                .take(usize::try_from(page.limit).expect("a small limit"))
                .collect();
            token = request.finish(&mut rows, |&id| id);
            pages.push(rows);
            if token.is_empty() {
                return pages;
            }
        }
    }

    #[test]
    fn pages_cover_the_list_once_in_order() {
        for (n, size, pages) in [(0, 3, 1), (3, 3, 1), (4, 3, 2), (7, 2, 4), (250, 0, 3)] {
            let walked = walk(n, size);
            assert_eq!(walked.len(), pages, "{n} rows, page_size {size}");
            assert_eq!(walked.concat(), ids(n), "{n} rows, page_size {size}");
        }
    }

    #[test]
    fn sizes_default_and_are_capped_and_never_negative() {
        let size = |s| PageRequest::parse("robots", String::new(), s, "").map(|r| r.size);
        assert_eq!(size(0).expect("default"), DEFAULT_PAGE_SIZE);
        assert_eq!(size(7).expect("7"), 7);
        assert_eq!(size(i32::MAX).expect("capped"), MAX_PAGE_SIZE);
        assert!(matches!(size(-1), Err(Error::InvalidArgument(m)) if m.contains("negative")));
    }

    #[test]
    fn a_token_serves_only_its_own_request() {
        let first = PageRequest::parse("artifacts", "round 1".into(), 1, "").expect("first");
        let token = first.finish(&mut vec![10, 11], |&id| id);
        let next = PageRequest::parse("artifacts", "round 1".into(), 1, &token).expect("next");
        assert_eq!(next.store_page().after, Some(10));
        for (list, filter) in [("artifacts", "round 2"), ("robots", "round 1")] {
            let err = PageRequest::parse(list, filter.into(), 1, &token).expect_err("refused");
            assert!(
                err.to_string().contains("belongs to another request"),
                "{err}"
            );
        }
        for bad in [
            "zz",
            "00",
            &hex::encode("artifacts;round 1;x"),
            &hex::encode("a;b"),
        ] {
            let err =
                PageRequest::parse("artifacts", "round 1".into(), 1, bad).expect_err("refused");
            assert!(err.to_string().contains("not a token"), "{bad}: {err}");
        }
    }
}
