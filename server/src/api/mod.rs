//! gRPC handlers: thin — authenticate, validate the request, call the domain,
//! convert. All proto ↔ domain conversions live in [`convert`].

pub mod admin;
pub mod artifact_list;
pub mod convert;
pub mod guard;
pub mod metrics_http;
pub mod paging;
pub mod parl;
