//! The privacy audit the report states: no artifact the server stores for the
//! round holds one of the robots' camera frames.
//!
//! Read back through the Admin service, as an auditor would, with the robots'
//! frames at hand (the demo has them on disk) to compare against:
//!
//! * every artifact a robot uploaded is of a kind that carries no frames, and
//!   every map bundle it uploaded holds only grey `semantic` / `instance`
//!   layers (no `image` layer, no colour PNG);
//! * the colour images the cloud painted (GENERATED_IMAGE_SET) are generated:
//!   none is pixel-identical to any robot frame.

use std::collections::HashSet;

use anyhow::{Context, Result, bail};
use futures::StreamExt;
use parl_client::Connection;
use parl_proto::bundle::{BundleSplitter, Layer};
use parl_proto::v1::{self as pb, ArtifactKind, download_response};
use serde::Serialize;
use sha2::{Digest, Sha256};

/// Kinds a robot may upload; none of them holds a frame.
pub const ROBOT_KINDS: [ArtifactKind; 7] = [
    ArtifactKind::EncoderUpdate,
    ArtifactKind::StyleHead,
    ArtifactKind::Discriminator,
    ArtifactKind::MapBundle,
    ArtifactKind::DatasetStats,
    ArtifactKind::LocalPolicy,
    ArtifactKind::Metrics,
];

/// What the audit found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PrivacyAudit {
    /// Artifacts stored for the round.
    pub artifacts: usize,
    /// Of them uploaded by robots.
    pub robot_artifacts: usize,
    /// Robot map bundles opened.
    pub bundles: usize,
    /// Grey PNG members decoded in them.
    pub members: usize,
    /// Cloud-painted images compared against every robot frame.
    pub generated_images: usize,
    /// Robot frames they were compared against.
    pub frames_compared: usize,
}

/// Identity of a frame's pixels (size + RGB bytes).
fn pixel_digest(width: u32, height: u32, rgb: &[u8]) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(width.to_le_bytes());
    h.update(height.to_le_bytes());
    h.update(rgb);
    h.finalize().into()
}

/// The pixel identities of frames, to audit against.
pub fn frame_digests<'a>(
    frames: impl IntoIterator<Item = &'a image::RgbImage>,
) -> HashSet<[u8; 32]> {
    frames
        .into_iter()
        .map(|f| pixel_digest(f.width(), f.height(), f.as_raw()))
        .collect()
}

pub async fn download(operator: &Connection, sha256: &str) -> Result<Vec<u8>> {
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

/// Checks one robot map bundle: grey maps only; returns its member count.
fn audit_robot_bundle(sha256: &str, bytes: &[u8]) -> Result<usize> {
    let mut splitter = BundleSplitter::new();
    let mut members = 0;
    for m in splitter.feed(bytes).context("bundle")? {
        if m.layer == Layer::Image {
            bail!("robot bundle {sha256} has an image layer");
        }
        let decoded = image::load_from_memory(&m.png).context("bundle member PNG")?;
        if decoded.color().has_color() {
            bail!("robot bundle {sha256} frame {} holds a colour PNG", m.frame);
        }
        members += 1;
    }
    splitter.finish().context("bundle")?;
    Ok(members)
}

/// Checks one painted image set: no member equals a robot frame; returns
/// its image count.
fn audit_generated(sha256: &str, bytes: &[u8], frames: &HashSet<[u8; 32]>) -> Result<usize> {
    let mut splitter = BundleSplitter::new();
    let mut images = 0;
    for m in splitter.feed(bytes).context("image set")? {
        let rgb = image::load_from_memory(&m.png)
            .context("image set member PNG")?
            .to_rgb8();
        if frames.contains(&pixel_digest(rgb.width(), rgb.height(), rgb.as_raw())) {
            bail!(
                "generated image set {sha256} frame {} is a copy of a robot's camera frame",
                m.frame
            );
        }
        images += 1;
    }
    splitter.finish().context("image set")?;
    Ok(images)
}

/// Audits every artifact of `round_id` against the robots' `frames`
/// ([`frame_digests`]); an error names the offending artifact.
pub async fn audit(
    operator: &Connection,
    round_id: u64,
    frames: &HashSet<[u8; 32]>,
) -> Result<PrivacyAudit> {
    let artifacts = operator
        .operator_artifacts(round_id, ArtifactKind::Unspecified)
        .await?;
    let mut audit = PrivacyAudit {
        artifacts: artifacts.len(),
        frames_compared: frames.len(),
        ..PrivacyAudit::default()
    };
    for a in &artifacts {
        let kind = ArtifactKind::try_from(a.kind).unwrap_or(ArtifactKind::Unspecified);
        let from_robot = a.owner_client_id != 0;
        if from_robot {
            audit.robot_artifacts += 1;
            if !ROBOT_KINDS.contains(&kind) {
                bail!(
                    "artifact {} uploaded by robot {} is a {}, which may hold frames",
                    a.sha256,
                    a.owner_client_id,
                    kind.as_str_name()
                );
            }
            if kind == ArtifactKind::MapBundle {
                let bytes = download(operator, &a.sha256).await?;
                audit.members += audit_robot_bundle(&a.sha256, &bytes)?;
                audit.bundles += 1;
            }
        } else if kind == ArtifactKind::GeneratedImageSet {
            let bytes = download(operator, &a.sha256).await?;
            audit.generated_images += audit_generated(&a.sha256, &bytes, frames)?;
        }
    }
    Ok(audit)
}

#[cfg(test)]
mod tests {
    use super::*;
    use parl_proto::bundle::{BundleIndex, BundleWriter};

    fn png(img: &image::RgbImage) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png)
            .expect("png");
        out.into_inner()
    }

    fn image_set(images: &[image::RgbImage]) -> Vec<u8> {
        let (w, h) = images[0].dimensions();
        let index = BundleIndex {
            version: parl_proto::bundle::VERSION,
            layers: vec![Layer::Image],
            height: h,
            width: w,
            frames: (0..images.len()).map(|i| format!("painted-{i}")).collect(),
            source: Vec::new(),
            tasks: Vec::new(),
        };
        let mut writer = BundleWriter::new(Vec::new(), index).expect("writer");
        for img in images {
            writer.push_frame(&[&png(img)]).expect("frame");
        }
        writer.finish().expect("finish")
    }

    #[test]
    fn a_copied_frame_among_generated_images_is_caught() {
        let frame =
            image::RgbImage::from_fn(8, 4, |x, y| image::Rgb([x as u8 * 20, y as u8 * 40, 7]));
        let painted = image::RgbImage::from_fn(8, 4, |x, _| image::Rgb([x as u8 * 20, 0, 0]));
        let frames = frame_digests([&frame]);
        assert_eq!(
            audit_generated("set", &image_set(std::slice::from_ref(&painted)), &frames)
                .expect("clean"),
            1
        );
        let err = audit_generated("set", &image_set(&[painted, frame]), &frames)
            .expect_err("a copy must be caught");
        assert!(err.to_string().contains("frame 1"), "{err}");
    }
}
