//! What the cloud did in the round, read back from its stored artifacts
//! through the Admin service (as any operator could): the augmented maps,
//! the quality filter's verdicts, the labelling farm's aggregated labels, and
//! the rows of the Fig. 5-style augmentation grid.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use anyhow::{Context, Result, bail};
use image::RgbImage;
use parl_client::Connection;
use parl_client::pipeline::RobotOutcome;
use parl_client::pipeline::data::RobotData;
use parl_proto::bundle::{BundleSplitter, Layer};
use parl_proto::v1::{self as pb, ArtifactKind};
use parl_server::cloud::aggregate::LabelSet;
use parl_server::cloud::paint::QualityScores;
use serde::Serialize;

use super::grid::GridRow;
use super::privacy::download;
use super::worlds::RobotWorld;

/// One augmented map as the cloud stored it.
#[derive(Debug, Clone)]
pub struct AugmentedMap {
    /// `r<robot id>/<frame name>`: the robot map it was made from.
    pub name: String,
    /// Train ids, row-major.
    pub semantic: Vec<u8>,
    /// Instance ids, row-major.
    pub instance: Vec<u16>,
}

/// The labelling farm in numbers.
#[derive(Debug, Clone, Serialize)]
pub struct FarmSummary {
    /// Augmented maps labelled.
    pub maps: usize,
    /// Maps that kept a label.
    pub kept: usize,
    /// Maps dropped, by reason (the reason's wording without its numbers).
    pub dropped: BTreeMap<String, usize>,
    /// Votes per kept map, mean.
    pub mean_votes: f32,
    /// Mean spread (max − min) of the inlier votes of kept maps.
    pub mean_inlier_spread: f32,
    /// Labels answered per labelling robot.
    pub answers_per_robot: BTreeMap<i64, usize>,
}

/// The cloud's side of the round.
#[derive(Debug, Clone)]
pub struct CloudOutcome {
    /// The augmented maps, in the order of the map set.
    pub maps: Vec<AugmentedMap>,
    /// New instances over the source maps, summed over all maps.
    pub inserted_instances: usize,
    /// Maps that received at least one new instance.
    pub maps_with_insertions: usize,
    /// The quality filter's verdicts.
    pub quality: QualityScores,
    /// The aggregated labels with provenance.
    pub labels: LabelSet,
    /// The farm in numbers.
    pub farm: FarmSummary,
    /// Rows of the augmentation grid (one per source robot).
    pub grid: Vec<GridRow>,
}

async fn only_artifact(
    operator: &Connection,
    round_id: u64,
    kind: ArtifactKind,
) -> Result<Vec<u8>> {
    let listed = operator
        .operator()
        .list_artifacts(pb::ListArtifactsRequest {
            round_id,
            kind: kind as i32,
        })
        .await?
        .into_inner()
        .artifacts;
    let cloud: Vec<_> = listed.iter().filter(|a| a.owner_client_id == 0).collect();
    match cloud.as_slice() {
        [one] => download(operator, &one.sha256).await,
        other => bail!(
            "round {round_id} has {} cloud {} artifacts, expected one",
            other.len(),
            kind.as_str_name()
        ),
    }
}

fn decode_maps(bytes: &[u8]) -> Result<Vec<AugmentedMap>> {
    let mut splitter = BundleSplitter::new();
    let members = splitter.feed(bytes).context("augmented map set")?;
    let index = splitter.finish().context("augmented map set")?;
    let mut maps: Vec<AugmentedMap> = index
        .frames
        .iter()
        .map(|name| AugmentedMap {
            name: name.clone(),
            semantic: Vec::new(),
            instance: Vec::new(),
        })
        .collect();
    for m in members {
        let img = image::load_from_memory(&m.png).context("augmented map PNG")?;
        let map = maps.get_mut(m.frame).context("member past the index")?;
        match m.layer {
            Layer::Semantic => map.semantic = img.to_luma8().into_raw(),
            Layer::Instance => map.instance = img.to_luma16().into_raw(),
            Layer::Image => bail!("an augmented map set holds an image layer"),
        }
    }
    Ok(maps)
}

fn painted_frame(bytes: &[u8], frame: usize) -> Result<RgbImage> {
    let mut splitter = BundleSplitter::new();
    let members = splitter.feed(bytes).context("generated image set")?;
    splitter.finish().context("generated image set")?;
    let member = members
        .into_iter()
        .find(|m| m.frame == frame)
        .with_context(|| format!("generated image set has no frame {frame}"))?;
    Ok(image::load_from_memory(&member.png)
        .context("generated image PNG")?
        .to_rgb8())
}

fn instance_ids(ids: impl IntoIterator<Item = u32>) -> BTreeSet<u32> {
    ids.into_iter().filter(|&i| i != 0).collect()
}

/// Drop reasons without their numbers, so equal reasons count together.
fn reason_kind(reason: &str) -> String {
    reason
        .split_whitespace()
        .filter(|w| !w.chars().any(|c| c.is_ascii_digit()))
        .collect::<Vec<_>>()
        .join(" ")
}

fn farm_summary(labels: &LabelSet) -> FarmSummary {
    let mut dropped = BTreeMap::new();
    let mut answers_per_robot = BTreeMap::new();
    let (mut votes, mut spread) = (0usize, 0f32);
    for map in &labels.maps {
        for vote in &map.votes {
            *answers_per_robot.entry(vote.robot).or_default() += vote.answers.len();
        }
        if map.kept {
            votes += map.votes.len();
            let inliers: Vec<f32> = map
                .votes
                .iter()
                .filter(|v| v.inlier)
                .map(|v| v.torque)
                .collect();
            let (lo, hi) = inliers
                .iter()
                .fold((f32::MAX, f32::MIN), |(lo, hi), &t| (lo.min(t), hi.max(t)));
            if !inliers.is_empty() {
                spread += hi - lo;
            }
        } else {
            let why = map
                .reason
                .as_deref()
                .map_or("no reason given".into(), reason_kind);
            *dropped.entry(why).or_default() += 1;
        }
    }
    let kept = labels.kept.max(1) as f32;
    FarmSummary {
        maps: labels.maps.len(),
        kept: labels.kept,
        dropped,
        mean_votes: votes as f32 / kept,
        mean_inlier_spread: spread / kept,
        answers_per_robot,
    }
}

/// Reads the cloud's artifacts of `round_id`; `robots` (with their data on
/// disk) give the source frames and maps the augmented maps came from.
pub async fn read(
    operator: &Connection,
    round_id: u64,
    robots: &[(RobotWorld, RobotOutcome)],
) -> Result<CloudOutcome> {
    let maps =
        decode_maps(&only_artifact(operator, round_id, ArtifactKind::AugmentedMapSet).await?)?;
    let quality: QualityScores = serde_json::from_slice(
        &only_artifact(operator, round_id, ArtifactKind::QualityScores).await?,
    )
    .context("QUALITY_SCORES")?;
    let labels: LabelSet =
        serde_json::from_slice(&only_artifact(operator, round_id, ArtifactKind::LabelSet).await?)
            .context("LABEL_SET")?;

    // Source frames and maps by the augmented map's name.
    let mut sources = HashMap::new();
    for (world, outcome) in robots {
        let data = RobotData::load(&world.data_dir)?;
        for s in data.train {
            sources.insert(format!("r{}/{}", outcome.client_id, s.name), s);
        }
    }
    let (mut inserted, mut with_insertions) = (0, 0);
    let mut first_per_robot: BTreeMap<String, usize> = BTreeMap::new();
    for (m, map) in maps.iter().enumerate() {
        let Some(source) = sources.get(&map.name) else {
            continue;
        };
        let before = instance_ids(
            source
                .instance
                .iter()
                .flat_map(|i| i.pixels().map(|p| u32::from(p.0[0]))),
        );
        let after = instance_ids(map.instance.iter().map(|&i| u32::from(i)));
        let new = after.difference(&before).count();
        inserted += new;
        if new > 0 {
            with_insertions += 1;
            let robot = map.name.split('/').next().unwrap_or_default().to_owned();
            first_per_robot.entry(robot).or_insert(m);
        }
    }

    let mut grid = Vec::new();
    for &m in first_per_robot.values() {
        let map = &maps[m];
        let source = &sources[&map.name];
        let mut painted = Vec::new();
        for style in &quality.styles {
            let set = style
                .image_sets
                .iter()
                .find(|s| (s.first_map as usize..(s.first_map + s.frames) as usize).contains(&m))
                .with_context(|| format!("style {} has no image of map {m}", style.style_robot))?;
            let bytes = download(operator, &set.sha256).await?;
            painted.push(painted_frame(&bytes, m - set.first_map as usize)?);
        }
        grid.push(GridRow {
            frame: source.rgb.clone(),
            semantic: source
                .semantic
                .as_ref()
                .map_or_else(Vec::new, |s| s.as_raw().clone()),
            augmented: map.semantic.clone(),
            painted,
        });
    }
    Ok(CloudOutcome {
        farm: farm_summary(&labels),
        maps,
        inserted_instances: inserted,
        maps_with_insertions: with_insertions,
        quality,
        labels,
        grid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drop_reasons_group_without_their_numbers() {
        assert_eq!(
            reason_kind("1 inlier vote(s) within 0.1 of the median 0.648, 2 needed"),
            "inlier vote(s) within of the median needed"
        );
    }
}
