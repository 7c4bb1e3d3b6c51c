//! A deadline on every unary call (`limits.request_timeout_ms`): a handler
//! that has not answered in time is answered DEADLINE_EXCEEDED and dropped.
//!
//! tonic's own `Server::timeout` bounds the whole handler of every method,
//! which for a client-streaming upload is the whole transfer: a 2 GiB
//! bundle over a slow link would be cut off. Those methods are left to
//! their transfer-rate rules (`transfer_slots`); server-streaming methods
//! answer at once with their stream and are not slowed by this either.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use tonic::body::Body;
use tower_layer::Layer;
use tower_service::Service;

/// The client-streaming methods the server serves, by HTTP/2 path: the only
/// calls whose handler runs as long as the peer sends.
pub const CLIENT_STREAMING: [&str; 4] = [
    "/parl.v1.Parl/UploadArtifact",
    "/parl.v1.Admin/UploadArtifact",
    "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
    "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
];

/// Wraps the server's routes in [`UnaryDeadline`].
#[derive(Debug, Clone, Copy)]
pub struct UnaryDeadlineLayer {
    limit: Duration,
}

impl UnaryDeadlineLayer {
    /// Unary calls get `limit`.
    pub fn new(limit: Duration) -> Self {
        Self { limit }
    }
}

impl<S> Layer<S> for UnaryDeadlineLayer {
    type Service = UnaryDeadline<S>;

    fn layer(&self, inner: S) -> Self::Service {
        UnaryDeadline {
            inner,
            limit: self.limit,
        }
    }
}

/// See the module doc.
#[derive(Debug, Clone)]
pub struct UnaryDeadline<S> {
    inner: S,
    limit: Duration,
}

impl<S, B> Service<http::Request<B>> for UnaryDeadline<S>
where
    S: Service<http::Request<B>, Response = http::Response<Body>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let streaming = CLIENT_STREAMING.contains(&request.uri().path());
        let answer = self.inner.call(request);
        let limit = self.limit;
        Box::pin(async move {
            if streaming {
                return answer.await;
            }
            match tokio::time::timeout(limit, answer).await {
                Ok(answer) => answer,
                Err(_) => Ok(tonic::Status::deadline_exceeded(format!(
                    "the server did not answer within request_timeout_ms ({} ms)",
                    limit.as_millis()
                ))
                .into_http()),
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every `rpc Name(stream …)` of the contract is in [`CLIENT_STREAMING`]:
    /// a new upload-like method cannot silently get the unary deadline.
    #[test]
    fn every_client_streaming_method_of_the_contract_is_listed() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../proto/parl/v1");
        let mut found = Vec::new();
        for entry in std::fs::read_dir(dir).expect("proto folder") {
            let text = std::fs::read_to_string(entry.expect("entry").path()).expect("proto");
            let mut service = String::new();
            for line in text.lines().map(str::trim) {
                if let Some(rest) = line.strip_prefix("service ") {
                    service = rest.trim_end_matches('{').trim().to_owned();
                }
                if let Some(rest) = line.strip_prefix("rpc ") {
                    let (name, args) = rest.split_once('(').expect("rpc Name(");
                    if args.trim_start().starts_with("stream ") {
                        found.push(format!("/parl.v1.{service}/{}", name.trim()));
                    }
                }
            }
        }
        assert_eq!(found.len(), 2, "{found:?}");
        for path in found {
            assert!(CLIENT_STREAMING.contains(&path.as_str()), "{path}");
        }
    }
}
