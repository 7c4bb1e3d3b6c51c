//! Storing what the cloud made: checked like an upload of the same kind
//! (size cap, content validator with the round's tensor specs), then stored
//! content-addressed with no robot, all of one step in one transaction.

use std::sync::Arc;

use parl_proto::v1::ArtifactKind;

use super::{Artifacts, CloudError, CloudResult, blocking};
use crate::artifacts::size_cap;
use crate::state::ServerState;
use crate::validate::{ContentValidator, Rules};

/// Validates and stores cloud-made artifacts of a round in one transaction;
/// returns their SHA-256 in the order given. Storing content that is
/// already stored only adds the (idempotent) reference.
pub async fn publish(
    state: &ServerState,
    round_id: i64,
    artifacts: Artifacts,
) -> CloudResult<Vec<String>> {
    let specs = state.model_specs(round_id).await?;
    let config = Arc::clone(&state.config);
    let artifacts = blocking(state, "publish", move || {
        for (kind, bytes) in &artifacts {
            check(&config, &specs, *kind, bytes)?;
        }
        Ok(artifacts)
    })
    .await?;
    let refs: Vec<(ArtifactKind, &[u8])> = artifacts
        .iter()
        .map(|(kind, bytes)| (*kind, bytes.as_slice()))
        .collect();
    let rows = state.store.store_cloud_artifacts(round_id, &refs).await?;
    for row in &rows {
        tracing::info!(
            round = round_id,
            sha256 = %row.sha256,
            kind = ArtifactKind::try_from(row.kind).map_or("?", |k| k.as_str_name()),
            size = row.size,
            "cloud artifact stored"
        );
    }
    Ok(rows.into_iter().map(|r| r.sha256).collect())
}

fn check(
    config: &crate::config::Config,
    specs: &crate::validate::ModelSpecs,
    kind: ArtifactKind,
    bytes: &[u8],
) -> CloudResult<()> {
    let cap = size_cap(&config.size_caps, kind);
    if bytes.len() as u64 > cap {
        return Err(CloudError::Store(crate::Error::TooLarge {
            kind: kind.as_str_name(),
            size: bytes.len() as u64,
            cap,
        }));
    }
    let rules = Rules {
        specs,
        class_ids: &config.class_ids,
        // The cloud's own sets hold robots × maps frames by construction.
        max_bundle_frames: usize::MAX,
    };
    let mut validator = ContentValidator::new(kind, bytes.len() as u64, rules)
        .ok_or_else(|| CloudError::Task(format!("no validator for {}", kind.as_str_name())))?;
    validator
        .feed(bytes)
        .and_then(|()| validator.finish())
        .map_err(|e| CloudError::Store(crate::Error::InvalidContent(e)))
}
