//! What the cloud did in the round, read back from its stored artifacts
//! through the Admin service (as any operator could): the augmented maps,
//! the quality filter's verdicts, the labelling farm's aggregated labels, and
//! the rows of the Fig. 5-style augmentation grid.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use anyhow::{Context, Result, bail};
use image::RgbImage;
use parl_client::Connection;
use parl_client::pipeline::RobotOutcome;
use parl_proto::bundle::{BundleSplitter, Layer};
use parl_proto::v1::ArtifactKind;
use parl_server::round::aggregate::{LabelSet, MapLabel};
use parl_server::round::quality::QualityScores;
use parl_server::round::steps::inputs::decode_images;
use parl_sim::world::Task;
use serde::Serialize;

use super::grid::{FilterExample, FilterExamples, GridRow};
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

/// How close the farm's answers are to the truth the demo knows: the
/// recorded torque of each augmented map's source frame (the inserted
/// instances are small and seldom change the expert's steering, so this is
/// the nearest truth there is for an augmented scene).
#[derive(Debug, Clone, Default, Serialize)]
pub struct LabelQuality {
    /// Kept maps compared.
    pub maps: usize,
    /// Mean |aggregated label − source torque| over kept maps.
    pub label_mae: f32,
    /// Share of kept maps whose label is off by more than 0.1.
    pub label_error_rate: f32,
    /// Mean |vote − source torque| per labelling robot, over every map it voted on.
    pub vote_mae: BTreeMap<i64, f32>,
    /// The same for answering 0.5 (straight) everywhere: the floor to beat.
    pub constant_mae: f32,
    /// Per task type of the source frame: the same figures over its maps.
    pub by_task: BTreeMap<String, TaskLabelQuality>,
}

/// [`LabelQuality`] over the maps whose source frame is of one task type.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TaskLabelQuality {
    /// Maps of the task type (kept or not).
    pub maps: usize,
    /// Of them, kept.
    pub kept: usize,
    /// Mean |aggregated label − source torque| over the kept ones.
    pub label_mae: f32,
    /// Share of the kept ones off by more than 0.1.
    pub label_error_rate: f32,
    /// Mean |vote − source torque| per labelling robot.
    pub vote_mae: BTreeMap<i64, f32>,
}

/// The truth the demo knows of a map's source frame: torque and task type.
pub type SourceTruth = (f32, Option<Task>);

/// Sums over maps of their label's and votes' errors against the truth.
#[derive(Debug, Default)]
struct Tally {
    maps: usize,
    kept: usize,
    error: f32,
    wrong: usize,
    /// Per labeller: summed |vote − truth| and votes.
    votes: BTreeMap<i64, (f32, usize)>,
}

impl Tally {
    fn add(&mut self, map: &MapLabel, truth: f32) {
        self.maps += 1;
        for v in &map.votes {
            let e = self.votes.entry(v.robot).or_default();
            e.0 += (v.torque - truth).abs();
            e.1 += 1;
        }
        if let Some(label) = map.label {
            let err = (label - truth).abs();
            self.kept += 1;
            self.error += err;
            self.wrong += usize::from(err > 0.1);
        }
    }

    fn label_mae(&self) -> f32 {
        per(self.error, self.kept)
    }

    fn label_error_rate(&self) -> f32 {
        per(self.wrong as f32, self.kept)
    }

    fn vote_mae(&self) -> BTreeMap<i64, f32> {
        self.votes
            .iter()
            .map(|(&r, &(s, k))| (r, per(s, k)))
            .collect()
    }
}

fn per(x: f32, k: usize) -> f32 {
    if k == 0 { 0.0 } else { x / k as f32 }
}

/// [`LabelQuality`] of `labels` against the `sources`' torques.
pub fn label_quality(
    labels: &LabelSet,
    truth_of: &dyn Fn(&str) -> Option<SourceTruth>,
) -> LabelQuality {
    let (mut all, mut constant) = (Tally::default(), 0f32);
    let mut tasks: BTreeMap<String, Tally> = BTreeMap::new();
    for map in &labels.maps {
        let Some((truth, task)) = truth_of(&map.frame) else {
            continue;
        };
        all.add(map, truth);
        tasks
            .entry(task.map_or("untagged", Task::as_str).to_owned())
            .or_default()
            .add(map, truth);
        if map.label.is_some() {
            constant += (0.5 - truth).abs();
        }
    }
    let by_task = tasks
        .into_iter()
        .map(|(task, t)| {
            let quality = TaskLabelQuality {
                maps: t.maps,
                kept: t.kept,
                label_mae: t.label_mae(),
                label_error_rate: t.label_error_rate(),
                vote_mae: t.vote_mae(),
            };
            (task, quality)
        })
        .collect();
    LabelQuality {
        by_task,
        maps: all.kept,
        label_mae: all.label_mae(),
        label_error_rate: all.label_error_rate(),
        vote_mae: all.vote_mae(),
        constant_mae: per(constant, all.kept),
    }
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
    /// The farm's labels against the source frames' torques.
    pub label_quality: LabelQuality,
    /// Rows of the augmentation grid (one per source robot).
    pub grid: Vec<GridRow>,
    /// Kept and removed paintings of each style.
    pub filter_examples: Vec<FilterExamples>,
}

/// The bytes of the one artifact of `kind` the cloud stored in `round_id`.
pub async fn only_artifact(
    operator: &Connection,
    round_id: u64,
    kind: ArtifactKind,
) -> Result<Vec<u8>> {
    let listed = operator.operator_artifacts(round_id, kind).await?;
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

/// Every image the cloud painted (`height`×`width`), per style in the
/// order of `quality.styles`, each style's in map order.
pub async fn painted_images(
    operator: &Connection,
    quality: &QualityScores,
    height: u32,
    width: u32,
) -> Result<Vec<Vec<RgbImage>>> {
    let mut styles = Vec::with_capacity(quality.styles.len());
    for style in &quality.styles {
        let mut sets: Vec<_> = style.image_sets.iter().collect();
        sets.sort_by_key(|s| s.first_map);
        let mut images = Vec::new();
        for set in sets {
            let bytes = download(operator, &set.sha256).await?;
            for rgb in decode_images(&bytes, height, width, "generated image set")? {
                images.push(
                    RgbImage::from_raw(width, height, rgb)
                        .context("generated image of the wrong size")?,
                );
            }
        }
        styles.push(images);
    }
    Ok(styles)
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
        let data = world.load_data(None)?;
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
    let filter_examples = filter_examples(operator, &quality, &maps).await?;
    let label_quality = label_quality(&labels, &|name| {
        let source = sources.get(name)?;
        Some((source.torque?, source.task))
    });
    Ok(CloudOutcome {
        farm: farm_summary(&labels),
        label_quality,
        maps,
        inserted_instances: inserted,
        maps_with_insertions: with_insertions,
        quality,
        labels,
        grid,
        filter_examples,
    })
}

/// Examples the report shows of each style's filter.
const FILTER_EXAMPLES: usize = 4;

/// Each style's highest-scoring kept and lowest-scoring removed paintings.
async fn filter_examples(
    operator: &Connection,
    quality: &QualityScores,
    maps: &[AugmentedMap],
) -> Result<Vec<FilterExamples>> {
    let mut sets: HashMap<String, Vec<u8>> = HashMap::new();
    let mut out = Vec::new();
    for style in &quality.styles {
        let mut order: Vec<usize> = (0..style.scores.len()).collect();
        order.sort_by(|&a, &b| style.scores[a].total_cmp(&style.scores[b]));
        let passed = |m: usize| style.passed.get(m).copied().unwrap_or(false);
        let removed: Vec<usize> = order
            .iter()
            .copied()
            .filter(|&m| !passed(m))
            .take(FILTER_EXAMPLES)
            .collect();
        let kept: Vec<usize> = order
            .iter()
            .rev()
            .copied()
            .filter(|&m| passed(m))
            .take(FILTER_EXAMPLES)
            .collect();
        let mut examples = FilterExamples {
            style_robot: style.style_robot,
            kept: Vec::new(),
            removed: Vec::new(),
        };
        for (m, is_kept) in kept
            .iter()
            .map(|&m| (m, true))
            .chain(removed.iter().map(|&m| (m, false)))
        {
            let set = style
                .image_sets
                .iter()
                .find(|s| (s.first_map as usize..(s.first_map + s.frames) as usize).contains(&m))
                .with_context(|| format!("style {} has no image of map {m}", style.style_robot))?;
            if !sets.contains_key(&set.sha256) {
                let bytes = download(operator, &set.sha256).await?;
                sets.insert(set.sha256.clone(), bytes);
            }
            let example = FilterExample {
                score: style.scores[m],
                painting: painted_frame(&sets[&set.sha256], m - set.first_map as usize)?,
                map: maps
                    .get(m)
                    .with_context(|| format!("no augmented map {m}"))?
                    .semantic
                    .clone(),
            };
            if is_kept {
                examples.kept.push(example);
            } else {
                examples.removed.push(example);
            }
        }
        out.push(examples);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_quality_compares_labels_and_votes_with_the_source_torque() {
        use parl_server::round::aggregate::{MapLabel, RobotVote};
        let vote = |robot, torque| RobotVote {
            robot,
            torque,
            weight: 1,
            inlier: true,
            answers: Vec::new(),
        };
        let map = |frame: &str, label, votes| MapLabel {
            map: 0,
            frame: frame.into(),
            task: None,
            label,
            median: label,
            kept: label.is_some(),
            reason: None,
            votes,
        };
        let labels = LabelSet {
            version: 1,
            round: 1,
            map_set: "m".into(),
            bound: 0.1,
            min_labellers: 2,
            weighting: parl_server::domain::LabelWeighting::Equal,
            kept: 2,
            dropped: 1,
            maps: vec![
                map("r1/a", Some(0.5), vec![vote(1, 0.5), vote(2, 0.7)]),
                map("r1/b", Some(0.2), vec![vote(1, 0.2), vote(2, 0.4)]),
                map("r1/c", None, vec![vote(1, 0.9)]),
                map("r9/unknown", Some(0.5), vec![vote(1, 0.0)]),
            ],
        };
        let truth = |name: &str| match name {
            "r1/a" => Some((0.4, Some(Task::Straight))),
            "r1/b" => Some((0.4, Some(Task::Obstacle))),
            "r1/c" => Some((0.5, Some(Task::Obstacle))),
            _ => None,
        };
        let q = label_quality(&labels, &truth);
        assert_eq!(q.maps, 2);
        assert!((q.label_mae - 0.15).abs() < 1e-6, "{q:?}");
        assert!((q.label_error_rate - 0.5).abs() < 1e-6);
        assert!((q.vote_mae[&1] - (0.1 + 0.2 + 0.4) / 3.0).abs() < 1e-6);
        assert!((q.vote_mae[&2] - 0.3 / 2.0).abs() < 1e-5);
        assert!((q.constant_mae - 0.1).abs() < 1e-6);
        let obstacle = &q.by_task["obstacle"];
        assert_eq!((obstacle.maps, obstacle.kept), (2, 1));
        assert!((obstacle.label_mae - 0.2).abs() < 1e-6);
        assert!((obstacle.label_error_rate - 1.0).abs() < 1e-6);
        assert!((obstacle.vote_mae[&1] - (0.2 + 0.4) / 2.0).abs() < 1e-6);
        assert_eq!(q.by_task["straight"].maps, 1);
    }

    #[test]
    fn drop_reasons_group_without_their_numbers() {
        assert_eq!(
            reason_kind(
                "1 inlier vote(s) within 0.1 of the median 0.648 hold 1 of 3 weight, no strict majority"
            ),
            "inlier vote(s) within of the median hold of weight, no strict majority"
        );
    }
}
