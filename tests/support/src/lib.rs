//! What the integration tests of `parl` and `parl-server`, and the server's
//! benches, share: a real server on `127.0.0.1:0` (in this process or as a
//! child process), the messages of an upload and the collection of a
//! download, small test content, a database's tables, a round's end, and
//! the Python SDK's interpreter.
//!
//! Dev-only: no crate depends on it outside `[dev-dependencies]`. Helpers
//! panic on failures of the harness itself (a test's setup failing is that
//! test failing); what a test asserts stays in the test.

pub mod content;
pub mod db;
pub mod foreign_datasets;
pub mod python;
pub mod round;
pub mod server;
pub mod transfer;

pub use content::{
    MapLayers, image_set, map_bundle_of, png, random_bytes, safetensors, sha256_hex,
};
pub use db::table_names;
pub use round::assert_closed;
pub use server::{LoopbackServer, ServerKeys, spawn_serve, spawn_serve_with_env};
pub use transfer::{collect_download, upload_messages, upload_messages_with};
