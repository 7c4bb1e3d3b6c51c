//! FINE_TUNE (design, "A round", step 9): the cloud's assisted policy,
//! fine-tuned on the robot's own training frames and evaluated as local IL
//! was — offline per task type before and after fine-tuning, in closed loop
//! after — then uploaded as LOCAL_POLICY with METRICS `{"policy": "parl"}`.

use std::sync::Arc;
use std::time::Instant;

use parl_dat::ParameterSetKind;
use parl_proto::v1::{self as pb, ArtifactKind};
use serde_json::json;

use super::worker::{Finish, Worker};
use crate::pipeline::labelling::read_image_set;
use crate::pipeline::local::evaluate;
use crate::pipeline::progress::FineTuneDone;
use crate::pipeline::rehearsal::{RehearsalParams, samples_of};
use crate::pipeline::training::{TrainedPolicy, TrainingConfig};
use crate::pipeline::{PipelineError, blocking, evaluation};
use parl_sim::dataset::Sample;

/// The fine-tuned policy's file in the round directory.
pub const PARL_POLICY_FILE: &str = "parl_policy.safetensors";

impl Worker<'_> {
    /// Downloads, evaluates, fine-tunes, evaluates, uploads.
    pub(super) async fn fine_tune(&mut self, item: &pb::WorkItem) -> Result<Finish, PipelineError> {
        let sha = Self::first_input(item, "the ASSISTED_POLICY to fine-tune")?;
        let default_epochs = u64::from(self.round.fine_tune_epochs.max(1));
        let epochs = Self::u64_param(item, "epochs", default_epochs)? as usize;
        let assisted = self
            .download_parameters_for(item, &sha, ParameterSetKind::Policy)
            .await?;
        let rehearsal = self.rehearsal_samples(item).await?;
        let rehearsed = rehearsal.len();
        let training = TrainingConfig {
            epochs,
            ..self.cfg.training.clone()
        };
        let (data, cfg, model, name) = (
            Arc::clone(&self.local.data),
            self.cfg.clone(),
            Arc::clone(&self.model),
            self.name.clone(),
        );
        // Per item, not per policy: two items fine-tuning the same policy on
        // different rehearsal sets must not resume from each other.
        let checkpoint = self.dir.join(format!("fine_tune_checkpoint-{}", item.id));
        let started = Instant::now();
        let (tuned, before, offline, closed_loop) = blocking(move || {
            let initial = TrainedPolicy::from_parameters(&model.policy, &assisted, Vec::new())?;
            let before = evaluation::offline(
                initial.net(),
                &model.policy,
                &data.heldout,
                cfg.error_threshold,
            )?;
            tracing::info!(robot = %name, mae = before.overall.mae, error_rate = before.overall.error_rate, "assisted policy before fine-tuning");
            let mut on_epoch = |epoch: usize, mse: f32| {
                tracing::info!(robot = %name, epoch, of = epochs, mse, "fine-tuning epoch");
            };
            tracing::info!(robot = %name, own = data.train.len(), rehearsed, "fine-tuning on own frames and the rehearsal set");
            let tuned = TrainedPolicy::fine_tune_selecting(
                data.train.iter().chain(&rehearsal),
                &data.validation,
                &model.policy,
                &training,
                &assisted,
                &checkpoint,
                &mut on_epoch,
            )?;
            let (offline, closed_loop) = evaluate(&data, &cfg, tuned.net(), &model.policy)?;
            tracing::info!(
                robot = %name,
                mae = offline.overall.mae,
                error_rate = offline.overall.error_rate,
                closed_loop_failure = closed_loop.as_ref().map(|c| c.overall_failure_rate),
                chosen_epoch = tuned.selection.as_ref().map(|s| s.chosen_epoch),
                "evaluated the PARL policy on held-out data"
            );
            Ok((tuned, before, offline, closed_loop))
        })
        .await?;
        self.progress
            .add_seconds("fine_tune_and_evaluate", started.elapsed().as_secs_f64());
        let policy_path = self.write(PARL_POLICY_FILE, &tuned.safetensors()?)?;
        let mut metrics = json!({
            "policy": "parl",
            "robot": self.name,
            "epochs": epochs,
            "rehearsal_frames": rehearsed,
            "final_train_mse": tuned.epoch_losses.last().copied().unwrap_or(0.0),
            "offline": offline,
            "assisted_before_fine_tune": { "offline": before },
        });
        if let Some(cl) = &closed_loop {
            metrics["closed_loop"] = serde_json::to_value(cl)?;
        }
        // Metrics hold no nulls: a run without a validation split says nothing.
        if let Some(selection) = &tuned.selection {
            metrics["selection"] = serde_json::to_value(selection)?;
        }
        let metrics_path =
            self.write("metrics_parl.json", &serde_json::to_vec_pretty(&metrics)?)?;
        let outputs = vec![
            self.upload(&policy_path, ArtifactKind::LocalPolicy).await?,
            self.upload(&metrics_path, ArtifactKind::Metrics).await?,
        ];
        self.progress.fine_tune = Some(FineTuneDone {
            work_id: item.id,
            assisted_policy: sha,
            epoch_losses: tuned.epoch_losses.clone(),
            selection: tuned.selection.clone(),
            rehearsal_frames: rehearsed,
            assisted_before_fine_tune: before,
            offline,
            closed_loop,
        });
        Ok(Finish::Complete {
            outputs,
            result: json!({ "epochs": epochs, "rehearsal_frames": rehearsed }),
        })
    }

    /// The item's rehearsal samples (none when `params_json` names no
    /// `rehearsal`): every set downloaded, decoded and paired with its labels.
    async fn rehearsal_samples(
        &mut self,
        item: &pb::WorkItem,
    ) -> Result<Vec<Sample>, PipelineError> {
        let bad = |problem: String| PipelineError::BadItem {
            work_id: item.id,
            problem,
        };
        let params: serde_json::Value = if item.params_json.trim().is_empty() {
            serde_json::Value::Null
        } else {
            serde_json::from_str(&item.params_json).map_err(|e| bad(format!("params_json: {e}")))?
        };
        let Some(value) = params.get("rehearsal") else {
            return Ok(Vec::new());
        };
        let params: RehearsalParams = serde_json::from_value(value.clone())
            .map_err(|e| bad(format!("params_json.rehearsal: {e}")))?;
        let mut samples = Vec::new();
        for set in params.sets {
            if !item.inputs.contains(&set.sha256) {
                return Err(bad(format!(
                    "params_json.rehearsal names {}, which is not an input of the item",
                    set.sha256
                )));
            }
            let path = self.download(&set.sha256, "parlbndl").await?;
            let frames = blocking(move || Ok(read_image_set(&path)?)).await?;
            samples.extend(samples_of(&set, frames)?);
        }
        Ok(samples)
    }
}
