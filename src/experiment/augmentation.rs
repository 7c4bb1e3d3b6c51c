//! Comparison 1 of `parl experiment` (paper Tables I and III, made
//! quantitative): colour jitter, random resized crop and DAT (semantic only,
//! style only, both) as ways to make more of a robot's scarce data.
//!
//! A FINISHED round supplies every DAT network (E_final, each robot's H_j
//! and D_j, the Where/What output, the labelling farm's labels), read back
//! through the Admin service ([`round`]). One robot — the *target* — is
//! given only a quarter of its training frames; each method turns those
//! inputs into samples ([`methods`]), which are measured for
//!
//! * samples produced per input and new instances inserted;
//! * discriminator pass rate: D of the intended style's robot, with the
//!   round's threshold ([`judge`]);
//! * style fidelity: a style classifier trained on real frames of every
//!   robot's environment recognises the intended robot
//!   ([`crate::fidelity::classifier`]);
//! * the downstream result: a policy trained on inputs + samples, torque MAE
//!   and per-task error rate on the target's held-out set ([`downstream`]),
//!
//! against "no augmentation" as the reference row. [`markdown`] and
//! [`charts`] write the report ([`report`]).

pub mod downstream;
pub mod judge;
pub mod methods;
mod report;
pub mod round;

#[cfg(test)]
mod tests;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use image::RgbImage;
use parl_client::Connection;
use parl_client::pipeline::data::RobotData;
use parl_server::round::steps::semantic::evenly_spaced;
use parl_sim::dataset::Sample;
use serde::Serialize;

use crate::demo::worlds::RobotWorld;
use crate::fidelity::ClassifierSteps;
use crate::fidelity::classifier::StyleClassifier;
use downstream::{Downstream, PolicyTraining};
use judge::{Judge, Judged};
use methods::{Generated, Input, Method};
use round::RoundArtifacts;

pub use report::{charts, markdown};

/// Mixed into the master seed so the augmentations' random streams differ
/// from the policies' (which use the seed itself). The colour jitter's
/// stream.
const JITTER_STREAM: u64 = 0xc010_0000;
/// The random crop's stream.
const CROP_STREAM: u64 = 0xc209_0000;

/// Why the study cannot run on a round.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    /// The round has not reached CLOSED.
    #[error("round {round} is {stage}; the augmentation study needs a CLOSED round")]
    NotFinished {
        /// The round.
        round: u64,
        /// Its stage (proto name).
        stage: String,
    },
    /// A robot of the study did not take part in the round.
    #[error("round {round} has no participant named {robot}")]
    UnknownRobot {
        /// The round.
        round: u64,
        /// The robot's name.
        robot: String,
    },
    /// The round's QUALITY_SCORES has no style of a robot.
    #[error("round {round}'s QUALITY_SCORES has no style of {robot}")]
    NoStyle {
        /// The round.
        round: u64,
        /// The robot's name.
        robot: String,
    },
    /// Not exactly one artifact of a kind.
    #[error(
        "round {round} has {found} {kind} artifacts of owner {owner} (0 = cloud), expected one"
    )]
    Artifacts {
        /// The round.
        round: u64,
        /// Artifact kind (proto name).
        kind: &'static str,
        /// Uploading robot, 0 for the cloud.
        owner: u64,
        /// How many were found.
        found: usize,
    },
    /// Fewer than two robots: there is no other style.
    #[error("the augmentation study needs at least two robots, got {0}")]
    TooFewRobots(usize),
}

/// What the study runs on.
#[derive(Debug, Clone, Copy)]
pub struct AugmentationInputs<'a> {
    /// An operator connection to the server that ran the round.
    pub operator: &'a Connection,
    /// A CLOSED round.
    pub round_id: u64,
    /// The round's robots with their data on disk (names as registered).
    pub robots: &'a [RobotWorld],
    /// Seeds the augmentations, the classifier and the policies.
    pub seed: u64,
    /// CI size: one target robot, fewer steps and seeds.
    pub quick: bool,
    /// Scratch directory for policy checkpoints (its contents are replaced).
    pub work_dir: &'a Path,
}

/// The study's sizes.
#[derive(Debug, Clone, Serialize)]
pub struct StudySizes {
    /// Copies per input of colour jitter and random resized crop.
    pub copies: usize,
    /// Share of its training frames the target robot keeps.
    pub scarce_fraction: f32,
    /// Target robots: the first `targets` robots (all when larger).
    pub targets: usize,
    /// Style classifier optimiser steps (rounded to whole epochs over the
    /// real frames): small data sets still get a trained classifier.
    pub classifier_steps: usize,
    /// Style classifier mini-batch size.
    pub classifier_batch: usize,
    /// Frames per task type of each environment's reference set, the
    /// classifier's training frames ([`crate::fidelity::reference_frames`]).
    pub classifier_frames_per_task: usize,
    /// Downstream policies.
    pub policy: PolicyTraining,
}

impl StudySizes {
    /// Quick (CI) or full sizes, seeded by `seed`.
    pub fn new(quick: bool, seed: u64) -> Self {
        let seeds = if quick { 2 } else { 3 };
        Self {
            copies: 2,
            scarce_fraction: 0.25,
            targets: if quick { 1 } else { usize::MAX },
            classifier_steps: if quick { 300 } else { 600 },
            classifier_batch: 32,
            classifier_frames_per_task: if quick {
                40
            } else {
                crate::fidelity::REFERENCE_FRAMES_PER_TASK
            },
            policy: PolicyTraining {
                steps: if quick { 120 } else { 400 },
                batch_size: 16,
                learning_rate: 1e-3,
                seeds: (0..seeds).map(|k| seed.wrapping_add(k)).collect(),
                // The robots' own offline evaluation threshold.
                error_threshold: parl_client::pipeline::PipelineConfig::new(0, PathBuf::new())
                    .error_threshold,
            },
        }
    }
}

/// The style classifier's own accuracy, on held-out real frames.
#[derive(Debug, Clone, Serialize)]
pub struct ClassifierReport {
    /// Real training frames per robot.
    pub train_frames: Vec<usize>,
    /// Whether they are reference frames of each robot's built-in
    /// environment ([`crate::fidelity::reference_frames`]) or, for data
    /// from outside the built-in world, the robots' own training frames.
    pub reference_frames: bool,
    /// Epochs trained.
    pub epochs: usize,
    /// Mean cross-entropy per epoch.
    pub epoch_losses: Vec<f32>,
    /// Accuracy on every robot's held-out frames together.
    pub heldout_accuracy: f32,
    /// Per robot, in study order.
    pub heldout_per_robot: Vec<f32>,
}

/// One method's measurements for one target robot.
#[derive(Debug, Clone, Serialize)]
pub struct MethodRow {
    /// The method.
    pub method: Method,
    /// Samples it produced (before filter and labels).
    pub samples: usize,
    /// `samples` per input.
    pub samples_per_input: f32,
    /// New instances over the input maps, each augmented map counted once
    /// (DAT both paints one augmented map in several styles).
    pub inserted: usize,
    /// `inserted` per input.
    pub inserted_per_input: f32,
    /// Share of samples the intended style's D scores at least the round's
    /// threshold; for "no augmentation", of the real input frames.
    pub pass_rate: Option<f32>,
    /// Mean score of that discriminator (clamped to [0, 1]): shows what a
    /// loose threshold hides.
    pub mean_score: Option<f32>,
    /// Share of samples the style classifier assigns to the intended robot;
    /// for "no augmentation", its accuracy on the target's held-out frames.
    pub fidelity: Option<f32>,
    /// Samples without a label (the farm dropped their map).
    pub unlabelled: usize,
    /// Samples added to the inputs for training (labelled, and passing the
    /// filter for DAT).
    pub trained_samples: usize,
    /// Mean |LABEL_SET label − input's own label| of samples with inserted
    /// instances: how much the farm thinks an insertion changes the torque.
    pub label_shift: Option<f32>,
    /// The policy trained with it.
    pub downstream: Downstream,
}

/// One image of the sample grid: (row label, images).
#[derive(Debug, Clone)]
pub struct ExampleRow {
    /// The method (or "input").
    pub label: String,
    /// Its samples of the example input (the input frame for "input").
    pub images: Vec<RgbImage>,
}

/// The study for one target robot.
#[derive(Debug, Clone, Serialize)]
pub struct TargetStudy {
    /// Robot name.
    pub robot: String,
    /// Its training frames in all.
    pub train_frames: usize,
    /// Frames it keeps (the inputs).
    pub inputs: usize,
    /// Inputs whose map the round augmented.
    pub inputs_augmented: usize,
    /// Held-out frames.
    pub heldout_frames: usize,
    /// What its quality filter judges with (`class colours` or `D_j`).
    pub judge: String,
    /// The score its filter keeps from.
    pub threshold: f32,
    /// One row per method, in [`Method::ALL`] order.
    pub rows: Vec<MethodRow>,
    /// Samples of one input, per method (for the grid).
    #[serde(skip)]
    pub examples: Vec<ExampleRow>,
}

/// The whole study.
#[derive(Debug, Clone, Serialize)]
pub struct AugmentationStudy {
    /// The round.
    pub round_id: u64,
    /// Its model preset.
    pub model_preset: String,
    /// Frame height and width.
    pub height: u32,
    /// Frame width.
    pub width: u32,
    /// The round's `filter_threshold` (for a robot judged by D_j).
    pub threshold: f32,
    /// Robots, in study order.
    pub robots: Vec<String>,
    /// Master seed.
    pub seed: u64,
    /// Quick sizes.
    pub quick: bool,
    /// Sizes.
    pub sizes: StudySizes,
    /// The style classifier.
    pub classifier: ClassifierReport,
    /// One per target robot.
    pub targets: Vec<TargetStudy>,
    /// Wall time of `run`.
    pub seconds: f64,
}

/// Runs the study on `inputs.round_id`.
pub async fn run(inputs: &AugmentationInputs<'_>) -> Result<AugmentationStudy> {
    let started = Instant::now();
    if inputs.robots.len() < 2 {
        return Err(StudyError::TooFewRobots(inputs.robots.len()).into());
    }
    let art = round::read(inputs.operator, inputs.round_id, inputs.robots).await?;
    let robots = inputs.robots.to_vec();
    let (seed, quick, work) = (inputs.seed, inputs.quick, inputs.work_dir.to_owned());
    let round_id = inputs.round_id;
    let mut study =
        tokio::task::spawn_blocking(move || compute(&art, &robots, round_id, seed, quick, &work))
            .await
            .context("augmentation study task")??;
    study.seconds = started.elapsed().as_secs_f64();
    Ok(study)
}

/// Everything after reading the round (CPU work).
fn compute(
    art: &RoundArtifacts,
    worlds: &[RobotWorld],
    round_id: u64,
    seed: u64,
    quick: bool,
    work: &Path,
) -> Result<AugmentationStudy> {
    let sizes = StudySizes::new(quick, seed);
    let data = worlds
        .iter()
        .map(|w| {
            w.load_data(Some((art.config.image_height, art.config.image_width)))
                .with_context(|| format!("{}'s data", w.name))
        })
        .collect::<Result<Vec<_>>>()?;
    let (classifier, classifier_report) = style_classifier(art, worlds, &data, &sizes, seed)?;
    tracing::info!(
        accuracy = classifier_report.heldout_accuracy,
        "style classifier trained on real frames"
    );
    let mut targets = Vec::new();
    for t in 0..sizes.targets.min(worlds.len()) {
        targets.push(study_target(
            art,
            worlds,
            &data,
            t,
            &classifier,
            &classifier_report,
            &sizes,
            seed,
            &work.join(&worlds[t].name),
        )?);
    }
    Ok(AugmentationStudy {
        round_id,
        model_preset: art.config.model_preset.clone(),
        height: art.config.image_height,
        width: art.config.image_width,
        threshold: art.config.filter_threshold,
        robots: worlds.iter().map(|w| w.name.clone()).collect(),
        seed,
        quick,
        sizes,
        classifier: classifier_report,
        targets,
        seconds: 0.,
    })
}

fn style_classifier(
    art: &RoundArtifacts,
    worlds: &[RobotWorld],
    data: &[RobotData],
    sizes: &StudySizes,
    seed: u64,
) -> Result<(StyleClassifier, ClassifierReport)> {
    let seed = seed ^ crate::fidelity::CLASSIFIER_STREAM;
    let environments: Vec<&str> = worlds.iter().map(|w| w.environment.as_str()).collect();
    let built_in = environments
        .iter()
        .all(|e| parl_sim::environments::by_name(e).is_some());
    let reference = built_in
        .then(|| {
            crate::fidelity::reference_frames(
                &environments,
                seed,
                sizes.classifier_frames_per_task,
                (art.config.image_height, art.config.image_width),
            )
        })
        .transpose()?;
    let train: Vec<Vec<&RgbImage>> = match &reference {
        Some(frames) => frames.iter().map(|f| f.iter().collect()).collect(),
        // A user's datasets have no environment to render a reference set
        // of, so their own training frames stand in (situations then tell
        // the robots apart too).
        None => data
            .iter()
            .map(|d| d.train.iter().map(|s| &s.rgb).collect())
            .collect(),
    };
    let frames: usize = train.iter().map(Vec::len).sum();
    let training = ClassifierSteps {
        steps: sizes.classifier_steps,
        batch: sizes.classifier_batch,
        seed,
    }
    .training(frames);
    let epochs = training.epochs;
    let classifier = StyleClassifier::train(&train, &art.model.policy, training)?;
    let mut per_robot = Vec::new();
    let (mut right, mut total) = (0f32, 0usize);
    for (k, d) in data.iter().enumerate() {
        let frames: Vec<&RgbImage> = d.heldout.iter().map(|s| &s.rgb).collect();
        let acc = classifier
            .accuracy(&frames, &vec![k; frames.len()])?
            .unwrap_or(0.);
        right += acc * frames.len() as f32;
        total += frames.len();
        per_robot.push(acc);
    }
    let report = ClassifierReport {
        train_frames: train.iter().map(Vec::len).collect(),
        reference_frames: reference.is_some(),
        epochs,
        epoch_losses: classifier.epoch_losses.clone(),
        heldout_accuracy: right / total.max(1) as f32,
        heldout_per_robot: per_robot,
    };
    Ok((classifier, report))
}

/// The target's inputs: a `scarce_fraction` of its training frames, taken
/// (evenly spaced) first among the frames whose maps the round augmented, so
/// DAT's semantic edits exist for as many inputs as the round made.
fn select_inputs(
    art: &RoundArtifacts,
    data: &RobotData,
    target: usize,
    fraction: f32,
) -> Result<Vec<Input>> {
    let robot = &art.robots[target];
    let augmented: HashMap<&str, usize> = art
        .sources
        .iter()
        .enumerate()
        .filter(|(_, s)| s.robot == robot.client_id)
        .map(|(m, s)| (s.frame.as_str(), m))
        .collect();
    let with_maps: Vec<&Sample> = data
        .train
        .iter()
        .filter(|s| robot.maps.contains_key(&s.name))
        .collect();
    let quota = ((data.train.len() as f32 * fraction).ceil() as usize).max(1);
    let (preferred, others): (Vec<&Sample>, Vec<&Sample>) = with_maps
        .into_iter()
        .partition(|s| augmented.contains_key(s.name.as_str()));
    let mut picked: Vec<&Sample> = evenly_spaced(preferred.len(), quota)
        .into_iter()
        .map(|i| preferred[i])
        .collect();
    let rest = quota.saturating_sub(picked.len());
    picked.extend(
        evenly_spaced(others.len(), rest)
            .into_iter()
            .map(|i| others[i]),
    );
    picked
        .into_iter()
        .map(|s| {
            let map = robot
                .maps
                .get(&s.name)
                .cloned()
                .with_context(|| format!("no map of {}", s.name))?;
            Ok(Input {
                sample: Sample {
                    semantic: None,
                    instance: None,
                    ..s.clone()
                },
                map,
                augmented: augmented.get(s.name.as_str()).copied(),
            })
        })
        .collect()
}

/// Every method's samples for one target.
fn generate(
    art: &RoundArtifacts,
    inputs: &[Input],
    target: usize,
    judge: &Judge,
    sizes: &StudySizes,
    seed: u64,
) -> Result<Vec<(Method, Vec<Generated>)>> {
    let semantic = methods::dat_semantic(art, inputs, target)?;
    let style = methods::dat_style(art, inputs, target)?;
    let both = methods::dat_both(art, inputs, target, &semantic, &style)?;
    Ok(vec![
        (Method::NoAugmentation, Vec::new()),
        (
            Method::ColourJitter,
            methods::colour_jitter(inputs, target, judge, sizes.copies, seed ^ JITTER_STREAM)?,
        ),
        (
            Method::RandomResizedCrop,
            methods::random_resized_crop(inputs, target, judge, sizes.copies, seed ^ CROP_STREAM)?,
        ),
        (Method::DatSemantic, semantic),
        (Method::DatStyle, style),
        (Method::DatBoth, both),
    ])
}

fn share(n: usize, of: usize) -> Option<f32> {
    (of > 0).then(|| n as f32 / of as f32)
}

#[allow(clippy::too_many_arguments)]
fn study_target(
    art: &RoundArtifacts,
    worlds: &[RobotWorld],
    data: &[RobotData],
    target: usize,
    classifier: &StyleClassifier,
    classifier_report: &ClassifierReport,
    sizes: &StudySizes,
    seed: u64,
    work: &Path,
) -> Result<TargetStudy> {
    let world = &worlds[target];
    let inputs = select_inputs(art, &data[target], target, sizes.scarce_fraction)?;
    let style = &art.robots[target].style;
    let judge = Judge::load(
        &art.model,
        style.filter.as_ref(),
        &style.discriminator.1,
        art.config.filter_threshold,
        &world.name,
    )?;
    let real_scores = judge.scores(
        &inputs
            .iter()
            .map(|i| Judged {
                rgb: i.sample.rgb.as_raw(),
                semantic: &i.map.semantic,
                instances: &i.map.instances,
            })
            .collect::<Vec<_>>(),
    )?;
    let threshold = judge.threshold();
    let generated = generate(art, &inputs, target, &judge, sizes, seed)?;
    tracing::info!(robot = %world.name, inputs = inputs.len(), "augmented samples made");
    let heldout = &data[target].heldout;
    let mut rows = Vec::new();
    for (method, samples) in &generated {
        rows.push(method_row(
            *method,
            samples,
            &inputs,
            &real_scores,
            threshold,
            classifier,
            classifier_report.heldout_per_robot[target],
            heldout,
            art,
            sizes,
            &work.join(method.name().replace(' ', "-")),
        )?);
        tracing::info!(robot = %world.name, method = method.name(), "policy trained and evaluated");
    }
    Ok(TargetStudy {
        robot: world.name.clone(),
        train_frames: data[target].train.len(),
        inputs: inputs.len(),
        inputs_augmented: inputs.iter().filter(|i| i.augmented.is_some()).count(),
        heldout_frames: heldout.len(),
        judge: judge.name().to_owned(),
        threshold,
        rows,
        examples: examples(&inputs, &generated),
    })
}

#[allow(clippy::too_many_arguments)]
fn method_row(
    method: Method,
    samples: &[Generated],
    inputs: &[Input],
    real_scores: &[f32],
    threshold: f32,
    classifier: &StyleClassifier,
    heldout_accuracy: f32,
    heldout: &[Sample],
    art: &RoundArtifacts,
    sizes: &StudySizes,
    work: &Path,
) -> Result<MethodRow> {
    let n_in = inputs.len().max(1) as f32;
    let passed = |s: &Generated| s.score >= threshold;
    let mean = |scores: &[f32]| {
        (!scores.is_empty()).then(|| scores.iter().sum::<f32>() / scores.len() as f32)
    };
    let (pass_rate, mean_score, fidelity) = if method == Method::NoAugmentation {
        (
            share(
                real_scores.iter().filter(|&&s| s >= threshold).count(),
                real_scores.len(),
            ),
            mean(real_scores),
            Some(heldout_accuracy),
        )
    } else {
        let frames: Vec<&RgbImage> = samples.iter().map(|s| &s.rgb).collect();
        let intended: Vec<usize> = samples.iter().map(|s| s.style).collect();
        (
            share(samples.iter().filter(|s| passed(s)).count(), samples.len()),
            mean(&samples.iter().map(|s| s.score).collect::<Vec<_>>()),
            classifier.accuracy(&frames, &intended)?,
        )
    };
    let environment = inputs
        .first()
        .map(|i| i.sample.environment.clone())
        .unwrap_or_default();
    let mut train: Vec<Sample> = inputs.iter().map(|i| i.sample.clone()).collect();
    let mut trained_samples = 0;
    for (k, s) in samples.iter().enumerate() {
        if s.label.is_none() || (method.filtered() && !passed(s)) {
            continue;
        }
        trained_samples += 1;
        train.push(Sample {
            name: format!("augmented-{k}"),
            rgb: s.rgb.clone(),
            semantic: None,
            instance: None,
            torque: s.label,
            task: s.task,
            environment: environment.clone(),
        });
    }
    let shifts: Vec<f32> = samples
        .iter()
        .filter(|s| s.inserted > 0)
        .filter_map(|s| Some((s.label? - inputs[s.input].sample.torque?).abs()))
        .collect();
    // One augmented map per input at most: count each input's insertions once.
    let inserted: usize = samples
        .iter()
        .map(|s| (s.input, s.inserted))
        .collect::<HashMap<usize, usize>>()
        .values()
        .sum();
    Ok(MethodRow {
        method,
        samples: samples.len(),
        samples_per_input: samples.len() as f32 / n_in,
        inserted,
        inserted_per_input: inserted as f32 / n_in,
        pass_rate,
        mean_score,
        fidelity,
        unlabelled: samples.iter().filter(|s| s.label.is_none()).count(),
        trained_samples,
        label_shift: (!shifts.is_empty()).then(|| shifts.iter().sum::<f32>() / shifts.len() as f32),
        downstream: downstream::evaluate(&train, heldout, &art.model.policy, &sizes.policy, work)?,
    })
}

/// Up to this many samples of the example input per method in the grid.
const EXAMPLES_PER_METHOD: usize = 4;

/// The samples of one input — the first whose map the round augmented — per
/// method, its frame first.
fn examples(inputs: &[Input], generated: &[(Method, Vec<Generated>)]) -> Vec<ExampleRow> {
    let Some(e) = inputs
        .iter()
        .position(|i| i.augmented.is_some())
        .or((!inputs.is_empty()).then_some(0))
    else {
        return Vec::new();
    };
    let mut rows = vec![ExampleRow {
        label: "input".into(),
        images: vec![inputs[e].sample.rgb.clone()],
    }];
    for (method, samples) in generated {
        let images: Vec<RgbImage> = samples
            .iter()
            .filter(|s| s.input == e)
            .take(EXAMPLES_PER_METHOD)
            .map(|s| s.rgb.clone())
            .collect();
        if !images.is_empty() {
            rows.push(ExampleRow {
                label: method.name().into(),
                images,
            });
        }
    }
    rows
}
