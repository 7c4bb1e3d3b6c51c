//! UPLOAD_ARTIFACTS (design, "A round", step 3): the robot's style head H_i
//! and discriminator D_i from its last generator sub-round, its map bundle
//! (semantic + instance maps, never frames), dataset statistics, and its
//! local IL policy with that policy's metrics. None of them holds a frame.

use std::collections::BTreeMap;

use parl_dat::ParameterSetKind;
use parl_proto::v1::{self as pb, ArtifactKind};
use parl_sim::dataset::Sample;
use serde_json::json;

use super::generator::{load_sub_round, parameter_files};
use super::map_bundle;
use super::work::{Finish, Worker};
use super::{PipelineError, blocking};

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
        let [_, head, discriminator] = blocking(move || {
            let trainer = load_sub_round(&model, &dir, last, encoder.as_ref(), seed)?;
            Ok(parameter_files(&trainer)?)
        })
        .await?;
        let data = std::sync::Arc::clone(&self.local.data);
        let (bundle, bundle_frames) =
            blocking(move || Ok(map_bundle::build(data.train_with_maps())?)).await?;
        let data = &self.local.data;
        let stats = json!({
            "train_frames": data.train.len(),
            "heldout_frames": data.heldout.len(),
            "frames_with_maps": bundle_frames,
            "frames_segmented": self.progress.segmentation.as_ref().map_or(0, |s| s.segmented),
            "train_tasks": task_counts(&data.train),
            "environment": data.world_environment.clone().unwrap_or_default(),
        });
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
