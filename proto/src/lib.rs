//! PARL's gRPC contract (package `parl.v1`, sources in `proto/parl/v1/`) and the
//! byte formats that travel inside artifacts ([`bundle`]); [`paging`] follows
//! the List calls' page tokens.
//!
//! `docs/contract.md` describes the services, their status codes and the
//! artifact kinds.

pub mod bundle;
pub mod paging;

/// Generated messages and services of package `parl.v1`.
#[allow(missing_debug_implementations, clippy::unwrap_used)]
pub mod v1 {
    tonic::include_proto!("parl.v1");

    /// Encoded `FileDescriptorSet` of every `parl.v1` file, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/parl_descriptor.bin"));
}

/// The buffer type of `UploadRequest.chunk` (see `build.rs`): a slice of
/// the receive buffer, cheap to clone; `Vec<u8>` converts into it without a
/// copy.
pub use prost::bytes::Bytes;

/// Largest chunk, in bytes, of one upload or download message (1 MiB).
pub const MAX_CHUNK_BYTES: usize = 1 << 20;

/// Metadata key of the bearer token.
pub const AUTHORIZATION: &str = "authorization";

/// Lowercase hex SHA-256 length.
pub const SHA256_HEX_LEN: usize = 64;
