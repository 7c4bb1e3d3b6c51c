//! UPLOAD_ARTIFACTS (design, "A round", step 3): the robot's style head H_i
//! and discriminator D_i from its last generator sub-round, its map bundle
//! (semantic + instance maps, never frames), dataset statistics with its
//! quality filter (`style_filter`), and its local IL policy with that
//! policy's metrics. None of them holds a frame.

use std::collections::BTreeMap;

use parl_dat::ParameterSetKind;
use parl_proto::v1::{self as pb, ArtifactKind};
use parl_sim::dataset::Sample;
use serde_json::json;

use super::worker::{Finish, Worker};
use crate::pipeline::data::RobotData;
use crate::pipeline::evaluation;
use crate::pipeline::generator::{load_sub_round, parameter_files};
use crate::pipeline::labeller::{LABELLER_FILE, paint_own, train_labeller};
use crate::pipeline::map_bundle;
use crate::pipeline::style_filter;
use crate::pipeline::training::{TrainedPolicy, TrainingConfig};
use crate::pipeline::{PipelineError, blocking, io};
use parl_dat::checkpoint::parameters_of;
use parl_dat::train::gan::GanTrainer;

/// Training frames per task type.
pub fn task_counts(samples: &[Sample]) -> BTreeMap<String, usize> {
    let mut counts = BTreeMap::new();
    for s in samples {
        if let Some(t) = s.task {
            *counts.entry(t.as_str().to_owned()).or_default() += 1;
        }
    }
    counts
}

/// The labeller's measurements in the round directory (local file, not
/// uploaded).
pub const LABELLER_REPORT: &str = "labeller.json";

/// Paints the robot's own maps with E_final ∘ H_i, trains the labelling
/// policy on real + painted frames and writes it to [`LABELLER_FILE`];
/// returns how the local and the labelling policy do on the painted
/// held-out maps (what labelling looks like), as JSON.
fn adapt_labeller(
    trainer: &GanTrainer,
    model: &parl_dat::Config,
    data: &RobotData,
    local: &TrainedPolicy,
    training: &TrainingConfig,
    round_dir: &std::path::Path,
    name: &str,
) -> Result<serde_json::Value, PipelineError> {
    let (h, w) = (model.height, model.width);
    let painted = paint_own(trainer.generator(), &data.train, model.num_classes, h, w)?;
    let labeller = train_labeller(
        &parameters_of(local.trainer.vars())?,
        &model.policy,
        &data.train,
        &painted,
        training,
        &round_dir.join("labeller_checkpoint"),
    )?;
    let path = round_dir.join(LABELLER_FILE);
    std::fs::write(&path, labeller.safetensors()?).map_err(io(&path))?;
    let at_size: Vec<Sample> = data
        .heldout
        .iter()
        .filter(|s| s.size() == (h as u32, w as u32))
        .cloned()
        .collect();
    let painted_heldout = paint_own(trainer.generator(), &at_size, model.num_classes, h, w)?;
    let score = |policy: &TrainedPolicy| {
        evaluation::offline(policy.net(), &model.policy, &painted_heldout, 0.1)
            .map(|r| r.overall.mae)
    };
    let (local_mae, labeller_mae) = (score(local)?, score(&labeller)?);
    tracing::info!(
        robot = name,
        painted = painted.len(),
        local_mae_on_painted_heldout = local_mae,
        labeller_mae_on_painted_heldout = labeller_mae,
        "labelling policy adapted to the robot's painted style"
    );
    Ok(json!({
        "painted_training_frames": painted.len(),
        "epochs": training.epochs,
        "painted_heldout_frames": painted_heldout.len(),
        "local_mae_on_painted_heldout": local_mae,
        "labeller_mae_on_painted_heldout": labeller_mae,
    }))
}

impl Worker<'_> {
    /// Writes and uploads every artifact of the stage; completes with all of them.
    pub(super) async fn upload_artifacts(
        &mut self,
        item: &pb::WorkItem,
    ) -> Result<Finish, PipelineError> {
        let last = self
            .progress
            .last_sub_round()
            .map(|s| s.sub_round)
            .ok_or_else(|| PipelineError::BadItem {
                work_id: item.id,
                problem: "this robot trained no generator sub-round in this round, so it has \
                          no style head or discriminator to upload"
                    .into(),
            })?;
        // E_final replaces the robot's own E (the head is not adapted further:
        // the contract's optional adaptation is left out).
        let encoder = match item.inputs.first() {
            Some(sha) => Some(
                self.download_parameters_for(item, sha, ParameterSetKind::Encoder)
                    .await?,
            ),
            None => None,
        };
        let (model, dir, seed) = (
            std::sync::Arc::clone(&self.model),
            self.dir.join("generator"),
            self.cfg.training.seed,
        );
        let (data, policy, round_dir, name) = (
            std::sync::Arc::clone(&self.local.data),
            std::sync::Arc::clone(&self.local.policy),
            self.dir.clone(),
            self.name.clone(),
        );
        let labeller_training = TrainingConfig {
            epochs: self.cfg.labeller_epochs,
            ..self.cfg.training.clone()
        };
        let started = std::time::Instant::now();
        let ([_, head, discriminator], labeller, style_filter) = blocking(move || {
            let trainer = load_sub_round(&model, &dir, last, encoder.as_ref(), seed)?;
            let files = parameter_files(&trainer)?;
            let style_filter = style_filter::calibrate(
                trainer.generator(),
                &data,
                model.num_classes,
                model.height,
                model.width,
            )?;
            let labeller = if labeller_training.epochs > 0 {
                Some(adapt_labeller(
                    &trainer,
                    &model,
                    &data,
                    &policy,
                    &labeller_training,
                    &round_dir,
                    &name,
                )?)
            } else {
                None
            };
            Ok((files, labeller, style_filter))
        })
        .await?;
        match &style_filter {
            Some(f) => tracing::info!(
                robot = self.name,
                classes = f.colours.classes.len(),
                threshold = f.threshold,
                calibration_paintings = f.calibration_paintings,
                "quality filter calibrated on the robot's own paintings"
            ),
            None => tracing::warn!(
                robot = self.name,
                "no validation frame with maps: the cloud filters this robot's style with its \
                 discriminator's score"
            ),
        }
        if let Some(report) = labeller {
            self.progress
                .add_seconds("labeller", started.elapsed().as_secs_f64());
            self.write(LABELLER_REPORT, &serde_json::to_vec_pretty(&report)?)?;
        }
        let data = std::sync::Arc::clone(&self.local.data);
        let (bundle, bundle_frames) =
            blocking(move || Ok(map_bundle::build(data.train_with_maps())?)).await?;
        let data = &self.local.data;
        let mut stats = json!({
            "train_frames": data.train.len(),
            "heldout_frames": data.heldout.len(),
            "validation_frames": data.validation.len(),
            "frames_with_maps": bundle_frames,
            "frames_segmented": self.progress.segmentation.as_ref().map_or(0, |s| s.segmented),
            "train_tasks": task_counts(&data.train),
            "environment": data.world_environment.clone().unwrap_or_default(),
        });
        if let Some(filter) = &style_filter {
            stats["style_filter"] = serde_json::to_value(filter)?;
        }
        let local =
            self.progress.local_il.clone().ok_or_else(|| {
                PipelineError::Worker("local IL has no recorded evaluation".into())
            })?;
        let mut metrics = json!({
            "policy": "local_il",
            "robot": self.name,
            "epochs": self.cfg.training.epochs,
            "final_train_mse": local.epoch_losses.last().copied().unwrap_or(0.0),
            "offline": local.offline,
        });
        if let Some(cl) = &local.closed_loop {
            metrics["closed_loop"] = serde_json::to_value(cl)?;
        }
        // Metrics hold no nulls: a run without a validation split says nothing.
        if let Some(selection) = &local.selection {
            metrics["selection"] = serde_json::to_value(selection)?;
        }
        let files = [
            (
                self.write("style_head.safetensors", &head)?,
                ArtifactKind::StyleHead,
            ),
            (
                self.write("discriminator.safetensors", &discriminator)?,
                ArtifactKind::Discriminator,
            ),
            (
                self.write("map_bundle.parlbndl", &bundle)?,
                ArtifactKind::MapBundle,
            ),
            (
                self.write("dataset_stats.json", &serde_json::to_vec_pretty(&stats)?)?,
                ArtifactKind::DatasetStats,
            ),
            (self.local.policy_path.clone(), ArtifactKind::LocalPolicy),
            (
                self.write(
                    "metrics_local_il.json",
                    &serde_json::to_vec_pretty(&metrics)?,
                )?,
                ArtifactKind::Metrics,
            ),
        ];
        let mut outputs = Vec::new();
        for (path, kind) in &files {
            outputs.push(self.upload(path, *kind).await?);
        }
        Ok(Finish::Complete {
            outputs,
            result: json!({ "bundle_frames": bundle_frames }),
        })
    }
}
