//! The finished round's artifacts, read back through the Admin service as any
//! operator could: the shared encoder E_final, every robot's head H_j,
//! discriminator D_j and map bundle, the augmented map set with its
//! provenance, the images the cloud painted, the filter's verdicts and the
//! aggregated labels. Everything is keyed by the study's robot order (the
//! order of `AugmentationInputs::robots`), not by client id.

use std::collections::HashMap;

use anyhow::{Context, Result};
use parl_client::Connection;
use parl_proto::bundle::FrameSource;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};
use parl_server::round::RoundConfig;
use parl_server::round::aggregate::LabelSet;
use parl_server::round::quality::QualityScores;
use parl_server::round::steps::inputs::{MapFrame, decode_images, decode_maps};
use parl_server::round::steps::paint::StyleInputs;
use parl_server::validate::json::style_filter_of;

use super::StudyError;
use crate::demo::privacy::download;
use crate::demo::worlds::RobotWorld;

/// One robot of the round, in study order.
#[derive(Debug, Clone)]
pub struct RoundRobot {
    /// Its client id on the server.
    pub client_id: u64,
    /// Its H_j and D_j as the round's QUALITY_SCORES names them.
    pub style: StyleInputs,
    /// Its MAP_BUNDLE, decoded, by frame name.
    pub maps: HashMap<String, MapFrame>,
}

/// What the study needs of the round.
#[derive(Debug, Clone)]
pub struct RoundArtifacts {
    /// The round's config (threshold, resolution, preset).
    pub config: RoundConfig,
    /// Its networks.
    pub model: parl_dat::Config,
    /// E_final's safetensors.
    pub encoder: Vec<u8>,
    /// Per robot, in study order.
    pub robots: Vec<RoundRobot>,
    /// Where each augmented map came from and what was inserted, by map index.
    pub sources: Vec<FrameSource>,
    /// The images the cloud painted: `painted[style][map]`, RGB8, styles in
    /// study order.
    pub painted: Vec<Vec<Vec<u8>>>,
    /// The filter's scores: `scores[style][map]`, styles in study order.
    pub scores: Vec<Vec<f32>>,
    /// The aggregated labels.
    pub labels: LabelSet,
}

async fn artifacts(
    operator: &Connection,
    round_id: u64,
    kind: ArtifactKind,
) -> Result<Vec<pb::ArtifactInfo>> {
    operator
        .operator_artifacts(round_id, kind)
        .await
        .with_context(|| format!("listing round {round_id}'s {}", kind.as_str_name()))
}

/// The single artifact of `kind` that `owner` (0 = the cloud) stored.
async fn only(
    operator: &Connection,
    round_id: u64,
    kind: ArtifactKind,
    owner: u64,
) -> Result<Vec<u8>> {
    let listed = artifacts(operator, round_id, kind).await?;
    let mine: Vec<_> = listed
        .iter()
        .filter(|a| a.owner_client_id == owner)
        .collect();
    match mine.as_slice() {
        [one] => download(operator, &one.sha256).await,
        other => Err(StudyError::Artifacts {
            round: round_id,
            kind: kind.as_str_name(),
            owner,
            found: other.len(),
        }
        .into()),
    }
}

/// The round, checked to be CLOSED.
async fn closed_round(operator: &Connection, round_id: u64) -> Result<pb::Round> {
    let round = operator
        .operator()
        .get_round(pb::GetRoundRequest { round_id })
        .await
        .with_context(|| format!("reading round {round_id}"))?
        .into_inner();
    if round.stage != RoundStage::Closed as i32 {
        let stage = RoundStage::try_from(round.stage).map_or("UNKNOWN", |s| s.as_str_name());
        return Err(StudyError::NotFinished {
            round: round_id,
            stage: stage.to_owned(),
        }
        .into());
    }
    Ok(round)
}

/// Client id of each robot of `worlds`, by name among the round's participants.
async fn client_ids(
    operator: &Connection,
    round: &pb::Round,
    worlds: &[RobotWorld],
) -> Result<Vec<u64>> {
    let registered = operator.operator_robots().await.context("listing robots")?;
    worlds
        .iter()
        .map(|w| {
            registered
                .iter()
                .find(|r| r.name == w.name && round.participants.contains(&r.client_id))
                .map(|r| r.client_id)
                .ok_or_else(|| {
                    StudyError::UnknownRobot {
                        round: round.id,
                        robot: w.name.clone(),
                    }
                    .into()
                })
        })
        .collect()
}

fn cloud_error(e: parl_server::round::steps::CloudError) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

/// Reads everything the study uses of round `round_id`; `worlds` name the
/// robots (their names as registered) in study order.
pub async fn read(
    operator: &Connection,
    round_id: u64,
    worlds: &[RobotWorld],
) -> Result<RoundArtifacts> {
    let round = closed_round(operator, round_id).await?;
    let config = parl_server::api::convert::round_config(&round.config.clone().unwrap_or_default())
        .map_err(|e| anyhow::anyhow!("round {round_id}'s config: {e}"))?;
    let model = parl_dat::Config::for_round(
        &config.model_preset,
        &config.policy_preset,
        config.image_height as usize,
        config.image_width as usize,
    )?;
    let (h, w) = (config.image_height, config.image_width);
    let ids = client_ids(operator, &round, worlds).await?;

    let quality: QualityScores =
        serde_json::from_slice(&only(operator, round_id, ArtifactKind::QualityScores, 0).await?)
            .context("QUALITY_SCORES")?;
    let labels: LabelSet =
        serde_json::from_slice(&only(operator, round_id, ArtifactKind::LabelSet, 0).await?)
            .context("LABEL_SET")?;
    let set = download(operator, &quality.map_set).await?;
    let (index, augmented) = decode_maps(&set, h, w, "AUGMENTED_MAP_SET").map_err(cloud_error)?;
    let encoder = download(operator, &quality.encoder).await?;

    let mut robots = Vec::with_capacity(ids.len());
    let mut painted = Vec::with_capacity(ids.len());
    let mut scores = Vec::with_capacity(ids.len());
    for (world, &id) in worlds.iter().zip(&ids) {
        let style = quality
            .styles
            .iter()
            .find(|s| s.style_robot == id as i64)
            .ok_or_else(|| StudyError::NoStyle {
                round: round_id,
                robot: world.name.clone(),
            })?;
        let mut frames = vec![Vec::new(); augmented.len()];
        for set in &style.image_sets {
            let what = format!("{}'s GENERATED_IMAGE_SET", world.name);
            let images = decode_images(&download(operator, &set.sha256).await?, h, w, &what)
                .map_err(cloud_error)?;
            for (k, rgb) in images.into_iter().enumerate() {
                let m = set.first_map as usize + k;
                *frames
                    .get_mut(m)
                    .with_context(|| format!("{what} reaches past map {m}"))? = rgb;
            }
        }
        let bundle = only(operator, round_id, ArtifactKind::MapBundle, id).await?;
        let what = format!("{}'s MAP_BUNDLE", world.name);
        let (_, maps) = decode_maps(&bundle, h, w, &what).map_err(cloud_error)?;
        let stats = only(operator, round_id, ArtifactKind::DatasetStats, id).await?;
        let what = format!("{}'s DATASET_STATS", world.name);
        let stats: serde_json::Value =
            serde_json::from_slice(&stats).with_context(|| what.clone())?;
        let filter = style_filter_of(&stats).with_context(|| what.clone())?;
        robots.push(RoundRobot {
            client_id: id,
            style: StyleInputs {
                robot: id as i64,
                head: (style.head.clone(), download(operator, &style.head).await?),
                discriminator: (
                    style.discriminator.clone(),
                    download(operator, &style.discriminator).await?,
                ),
                filter,
            },
            maps: maps.into_iter().map(|m| (m.name.clone(), m)).collect(),
        });
        painted.push(frames);
        scores.push(style.scores.clone());
    }
    Ok(RoundArtifacts {
        config,
        model,
        encoder,
        robots,
        sources: index.source,
        painted,
        scores,
        labels,
    })
}
