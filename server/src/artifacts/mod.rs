//! The artifact store's domain logic: streamed, validated, resumable uploads;
//! resumable downloads; who may read what.

mod access;
mod download;
mod gc;
mod upload;

pub use crate::transfer_slots::{SlotClaim, TransferSlots};
pub use access::readable_ref;
pub use download::{DownloadStream, download};
pub use gc::{GcReport, collect_stale_uploads, run_staged_upload_gc};
pub use upload::{UploadOutcome, receive_upload, upload_status};

use parl_proto::v1::ArtifactKind;

use crate::config::SizeCaps;
use crate::error::{Error, Result};
use crate::validate::{Format, format_of, kind_key};

/// The size cap of a kind.
pub fn size_cap(caps: &SizeCaps, kind: ArtifactKind) -> u64 {
    if let Some(cap) = caps.by_kind.get(&kind_key(kind)) {
        return *cap;
    }
    match format_of(kind) {
        Some(Format::Safetensors) => caps.model,
        Some(Format::MapBundle | Format::ImageBundle) => caps.bundle,
        Some(Format::JsonObject | Format::Metrics | Format::DatasetStats) | None => caps.json,
    }
}

/// Checks a client-given SHA-256 is 64 lowercase hex characters.
pub fn check_sha256(sha256: &str) -> Result<()> {
    let ok = sha256.len() == parl_proto::SHA256_HEX_LEN
        && sha256
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b));
    if ok {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!(
            "sha256 {sha256:?} is not 64 lowercase hex characters"
        )))
    }
}

/// Kinds made by the cloud that every robot may read.
pub fn is_shared_kind(kind: ArtifactKind) -> bool {
    matches!(
        kind,
        ArtifactKind::SharedEncoder | ArtifactKind::AssistedPolicy
    )
}
