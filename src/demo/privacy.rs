//! The privacy audit the report states: every artifact the server stores for
//! the round is of a kind that carries no frames, and every map bundle holds
//! only grey `semantic` / `instance` layers (no `image` layer, no RGB PNG).
//! Read back through the Admin service, as an auditor would.

use anyhow::{Context, Result, bail};
use futures::StreamExt;
use parl_client::Connection;
use parl_proto::bundle::{BundleSplitter, Layer};
use parl_proto::v1::{self as pb, ArtifactKind, download_response};
use serde::Serialize;

/// Kinds stored in this build's rounds; none of them holds a frame (the
/// network weights are trained on frames but store only parameters).
pub const FRAME_FREE_KINDS: [ArtifactKind; 8] = [
    ArtifactKind::SharedEncoder,
    ArtifactKind::EncoderUpdate,
    ArtifactKind::StyleHead,
    ArtifactKind::Discriminator,
    ArtifactKind::MapBundle,
    ArtifactKind::DatasetStats,
    ArtifactKind::LocalPolicy,
    ArtifactKind::Metrics,
];

/// What the audit found.
#[derive(Debug, Clone, Serialize)]
pub struct PrivacyAudit {
    /// Artifacts stored for the round.
    pub artifacts: usize,
    /// Map bundles opened.
    pub bundles: usize,
    /// PNG members decoded in them (all grey).
    pub members: usize,
}

async fn download(operator: &Connection, sha256: &str) -> Result<Vec<u8>> {
    let mut stream = operator
        .operator()
        .download_artifact(pb::DownloadRequest {
            sha256: sha256.to_owned(),
            offset: 0,
        })
        .await?
        .into_inner();
    let mut bytes = Vec::new();
    while let Some(msg) = stream.next().await {
        if let Some(download_response::Msg::Chunk(chunk)) = msg?.msg {
            bytes.extend_from_slice(&chunk);
        }
    }
    Ok(bytes)
}

/// Audits every artifact of `round_id`; an error names the offending one.
pub async fn audit(operator: &Connection, round_id: u64) -> Result<PrivacyAudit> {
    let artifacts = operator
        .operator()
        .list_artifacts(pb::ListArtifactsRequest { round_id, kind: 0 })
        .await?
        .into_inner()
        .artifacts;
    let mut bundles = 0;
    let mut members = 0;
    for a in &artifacts {
        let kind = ArtifactKind::try_from(a.kind).unwrap_or(ArtifactKind::Unspecified);
        if !FRAME_FREE_KINDS.contains(&kind) {
            bail!(
                "artifact {} is a {}, which may hold frames",
                a.sha256,
                kind.as_str_name()
            );
        }
        if kind != ArtifactKind::MapBundle {
            continue;
        }
        bundles += 1;
        let bytes = download(operator, &a.sha256).await?;
        let mut splitter = BundleSplitter::new();
        for m in splitter.feed(&bytes).context("bundle")? {
            if m.layer == Layer::Image {
                bail!("bundle {} has an image layer", a.sha256);
            }
            let decoded = image::load_from_memory(&m.png).context("bundle member PNG")?;
            if decoded.color().has_color() {
                bail!("bundle {} frame {} holds a colour PNG", a.sha256, m.frame);
            }
            members += 1;
        }
        splitter.finish().context("bundle")?;
    }
    Ok(PrivacyAudit {
        artifacts: artifacts.len(),
        bundles,
        members,
    })
}
