//! The work loop: lease what the server offers (PollWork), do it, answer
//! (CompleteWork / SubmitLabels), or give it back with FailWork — permanent
//! when retrying cannot help — and carry on. Stops when the round is CLOSED;
//! a FAILED round is an error with the server's reason.

use std::sync::Arc;
use std::time::{Duration, Instant};

use parl_dat::ParameterSetKind;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage, WorkKind};
use serde_json::json;
use tonic::Code;

mod fine_tune;
mod uploads;
mod worker;

pub use worker::{Finish, Worker};

use crate::pipeline::generator::{GeneratorTraining, PairSource, parameter_files, train_sub_round};
use crate::pipeline::labeller::LABELLER_FILE;
use crate::pipeline::labelling::{label_frames, random_labels, read_image_set};
use crate::pipeline::local::read_policy;
use crate::pipeline::progress::{HeldItem, LabelsDone, SubRoundDone};
use crate::pipeline::training::TrainedPolicy;
use crate::pipeline::{Labeller, ParlScores, PipelineError, RobotOutcome, blocking};

/// Longest pause between polls when no work is offered.
const MAX_IDLE: Duration = Duration::from_secs(2);
/// Shortest pause between polls.
const MIN_IDLE: Duration = Duration::from_millis(20);

/// The stage a work kind belongs to.
fn stage_of(kind: i32) -> Option<RoundStage> {
    Some(match WorkKind::try_from(kind).ok()? {
        WorkKind::TrainGenerator => RoundStage::GeneratorTraining,
        WorkKind::UploadArtifacts => RoundStage::Uploads,
        WorkKind::Label => RoundStage::Labelling,
        WorkKind::FineTune => RoundStage::FineTuning,
        WorkKind::Unspecified => return None,
    })
}

fn kind_name(kind: i32) -> &'static str {
    WorkKind::try_from(kind).map_or("UNKNOWN", |k| k.as_str_name())
}

impl Worker<'_> {
    /// Works until the round is CLOSED (or `leave_at` is reached with no work
    /// offered); returns the stage it left at.
    pub async fn run(&mut self) -> Result<RoundStage, PipelineError> {
        let round_id = self.cfg.round_id;
        let mut robot = self.conn.robot();
        loop {
            let round = robot
                .get_round(pb::GetRoundRequest { round_id })
                .await?
                .into_inner();
            let stage = RoundStage::try_from(round.stage).unwrap_or(RoundStage::Unspecified);
            match stage {
                RoundStage::Closed => return Ok(stage),
                RoundStage::Failed => {
                    return Err(PipelineError::RoundFailed {
                        round_id,
                        reason: round.failure_reason,
                    });
                }
                _ => {}
            }
            let held = self
                .progress
                .held
                .take()
                .filter(|h| stage_of(h.kind) == Some(stage))
                .map(|h| h.to_work_item(round_id));
            let (item, retry_ms) = match held {
                Some(item) => {
                    tracing::info!(robot = %self.name, work = item.id, kind = kind_name(item.kind), "redoing the item held before a restart");
                    (Some(item), 0)
                }
                None => {
                    let polled = robot
                        .poll_work(pb::PollWorkRequest { round_id })
                        .await?
                        .into_inner();
                    (polled.item, polled.retry_after_ms)
                }
            };
            let Some(item) = item else {
                if self
                    .cfg
                    .leave_at
                    .is_some_and(|at| stage as i32 >= at as i32)
                {
                    tracing::info!(robot = %self.name, stage = stage.as_str_name(), "leaving the round's work loop");
                    return Ok(stage);
                }
                let idle = Duration::from_millis(u64::from(retry_ms)).clamp(MIN_IDLE, MAX_IDLE);
                tokio::time::sleep(idle).await;
                continue;
            };
            self.progress.held = Some(HeldItem::from(&item));
            self.progress.save(&self.dir)?;
            self.process(&item).await?;
            self.progress.held = None;
            self.progress.save(&self.dir)?;
        }
    }

    /// Does one item and answers the server; an item that fails is given back
    /// (an error only when the server cannot be told).
    async fn process(&mut self, item: &pb::WorkItem) -> Result<(), PipelineError> {
        let kind = kind_name(item.kind);
        tracing::info!(robot = %self.name, work = item.id, kind, sub_round = item.sub_round, attempt = item.attempt, "work item leased");
        let started = Instant::now();
        let outcome = match WorkKind::try_from(item.kind) {
            Ok(WorkKind::TrainGenerator) => self.train_generator(item).await,
            Ok(WorkKind::UploadArtifacts) => self.upload_artifacts(item).await,
            Ok(WorkKind::Label) => self.label(item).await,
            Ok(WorkKind::FineTune) => self.fine_tune(item).await,
            _ => Err(PipelineError::BadItem {
                work_id: item.id,
                problem: format!("unknown work kind {}", item.kind),
            }),
        };
        let mut robot = self.conn.robot();
        let answer = match outcome {
            Ok(Finish::Complete { outputs, result }) => robot
                .complete_work(pb::CompleteWorkRequest {
                    work_id: item.id,
                    outputs,
                    result_json: result.to_string(),
                })
                .await
                .map(|_| ()),
            Ok(Finish::Answered) => Ok(()),
            Err(error) => {
                let permanent = error.is_permanent();
                tracing::warn!(robot = %self.name, work = item.id, kind, permanent, %error, "work item failed; giving it back");
                robot
                    .fail_work(pb::FailWorkRequest {
                        work_id: item.id,
                        reason: format!("{}: {error}", self.name),
                        permanent,
                    })
                    .await
                    .map(|_| ())
            }
        };
        match answer {
            Ok(()) => {}
            // The lease expired and the item went elsewhere (or was finished):
            // nothing to answer any more.
            Err(status) if status.code() == Code::FailedPrecondition => {
                tracing::warn!(robot = %self.name, work = item.id, %status, "lease lost before answering");
            }
            Err(status) => return Err(status.into()),
        }
        let seconds = started.elapsed().as_secs_f64();
        self.progress.add_seconds(
            &kind.to_ascii_lowercase().replace("work_kind_", ""),
            seconds,
        );
        tracing::info!(robot = %self.name, work = item.id, kind, seconds = format!("{seconds:.1}"), "work item finished");
        Ok(())
    }

    /// The policy that answers LABEL items: the labelling policy adapted to
    /// the robot's painted style when UPLOAD_ARTIFACTS made one (its file
    /// survives a restart), else the local IL policy.
    fn labelling_policy(&self) -> Result<Arc<TrainedPolicy>, PipelineError> {
        let path = self.dir.join(LABELLER_FILE);
        if self.cfg.labeller_epochs == 0 || !path.exists() {
            return Ok(Arc::clone(&self.local.policy));
        }
        let config = &self.local.policy.config;
        let params = read_policy(&path, config)?;
        Ok(Arc::new(TrainedPolicy::from_parameters(
            config,
            &params,
            Vec::new(),
        )?))
    }

    fn pairs(&mut self) -> Result<Arc<PairSource>, PipelineError> {
        if let Some(p) = &self.pairs {
            return Ok(Arc::clone(p));
        }
        let pairs = Arc::new(PairSource::new(
            self.local.data.train_with_maps(),
            self.model.num_classes,
            self.model.height,
            self.model.width,
        )?);
        self.pairs = Some(Arc::clone(&pairs));
        Ok(pairs)
    }

    /// TRAIN_GENERATOR: one federated sub-round from the shared encoder E_s.
    async fn train_generator(&mut self, item: &pb::WorkItem) -> Result<Finish, PipelineError> {
        let encoder_in = Self::first_input(item, "the SHARED_ENCODER E_s to start from")?;
        let default_epochs = u64::from(self.round.generator_local_epochs.max(1));
        let epochs = Self::u64_param(item, "local_epochs", default_epochs)? as usize;
        let encoder = self
            .download_parameters_for(item, &encoder_in, ParameterSetKind::Encoder)
            .await?;
        let s = item.sub_round;
        let previous = self
            .progress
            .generator
            .iter()
            .map(|d| d.sub_round)
            .filter(|&p| p < s)
            .max();
        let pairs = self.pairs()?;
        let training = GeneratorTraining {
            batch_size: self.cfg.generator_batch_size,
            seed: self.cfg.training.seed,
            progress: self.cfg.training.progress,
        };
        let (model, dir, name) = (
            Arc::clone(&self.model),
            self.dir.join("generator"),
            self.name.clone(),
        );
        let (encoder_update, losses) = blocking(move || {
            let mut on_epoch = |epoch: usize, l: &crate::pipeline::generator::SubRoundLosses| {
                tracing::info!(robot = %name, sub_round = s, epoch, of = epochs, l1 = l.l1, d_real = l.d_real, d_fake = l.d_fake, g_gan = l.g_gan, g_fm = l.g_fm, "generator epoch");
            };
            let (trainer, losses) = train_sub_round(
                &model, &pairs, &encoder, &dir, s, previous, epochs, &training, &mut on_epoch,
            )?;
            let [e, _, _] = parameter_files(&trainer)?;
            Ok((e, losses))
        })
        .await?;
        let path = self.write(
            &format!("generator/encoder_update-{s}.safetensors"),
            &encoder_update,
        )?;
        let sha = self.upload(&path, ArtifactKind::EncoderUpdate).await?;
        self.progress.generator.retain(|d| d.sub_round != s);
        self.progress.generator.push(SubRoundDone {
            work_id: item.id,
            sub_round: s,
            encoder_in,
            encoder_update: sha.clone(),
            samples: losses.samples,
            epochs: losses.epochs,
            l1: losses.l1,
            d_real: losses.d_real,
            d_fake: losses.d_fake,
            g_gan: losses.g_gan,
            g_fm: losses.g_fm,
        });
        Ok(Finish::Complete {
            outputs: vec![sha],
            result: json!({
                "samples": losses.samples,
                "l1": losses.l1,
                "d_real": losses.d_real,
                "d_fake": losses.d_fake,
            }),
        })
    }

    /// LABEL: the local policy's torque for every frame of the image set.
    async fn label(&mut self, item: &pb::WorkItem) -> Result<Finish, PipelineError> {
        let set = Self::first_input(item, "the GENERATED_IMAGE_SET to label")?;
        let path = self.download(&set, "parlbndl").await?;
        let expected = Self::u64_param(item, "frames", 0)? as usize;
        let policy = self.labelling_policy()?;
        let (name, progress, work_id) = (self.name.clone(), self.cfg.training.progress, item.id);
        let labeller = self.cfg.labeller;
        let labels = blocking(move || {
            let mut frames = read_image_set(&path)?;
            if frames.len() < expected {
                return Err(PipelineError::BadItem {
                    work_id,
                    problem: format!(
                        "image set {} has {} frames, the task has {expected}",
                        path.display(),
                        frames.len()
                    ),
                });
            }
            if expected > 0 {
                frames.truncate(expected);
            }
            let bar = if progress {
                indicatif::ProgressBar::new(frames.len() as u64)
            } else {
                indicatif::ProgressBar::hidden()
            };
            let labels = match labeller {
                Labeller::LocalPolicy => {
                    label_frames(policy.net(), &policy.config, &frames, &mut |n| {
                        bar.inc(n as u64);
                    })?
                }
                Labeller::Random { seed } => random_labels(seed ^ work_id, frames.len()),
            };
            bar.finish_and_clear();
            tracing::info!(robot = %name, work = work_id, frames = labels.len(), "labelled");
            Ok(labels)
        })
        .await?;
        let response = self
            .conn
            .robot()
            .submit_labels(pb::SubmitLabelsRequest {
                work_id: item.id,
                labels: labels
                    .iter()
                    .enumerate()
                    .map(|(i, &torque)| pb::Label {
                        frame_index: i as u32,
                        torque,
                    })
                    .collect(),
            })
            .await;
        let accepted = match response {
            Ok(r) => r.into_inner().accepted,
            Err(status) if status.code() == Code::FailedPrecondition => {
                tracing::warn!(robot = %self.name, work = item.id, %status, "lease lost before the labels were stored");
                return Ok(Finish::Answered);
            }
            Err(status) => return Err(status.into()),
        };
        let mean = labels.iter().sum::<f32>() / labels.len().max(1) as f32;
        self.progress.labels.retain(|l| l.work_id != item.id);
        self.progress.labels.push(LabelsDone {
            work_id: item.id,
            image_set: set,
            frames: labels.len(),
            mean_torque: mean,
            accepted,
        });
        Ok(Finish::Answered)
    }

    /// What the robot did, for a report.
    pub fn outcome(&self, client_id: u64, final_stage: RoundStage) -> RobotOutcome {
        let p = &self.progress;
        let data = &self.local.data;
        let local = p.local_il.clone();
        let uploaded_bundle = p
            .uploads
            .iter()
            .any(|u| u.kind == ArtifactKind::MapBundle.as_str_name());
        let bundle_frames = if uploaded_bundle {
            data.train_with_maps().count()
        } else {
            0
        };
        RobotOutcome {
            name: self.name.clone(),
            client_id,
            round_id: self.cfg.round_id,
            final_stage: final_stage.as_str_name().to_owned(),
            model_preset: self.round.model_preset.clone(),
            height: self.round.image_height,
            width: self.round.image_width,
            train_frames: data.train.len(),
            validation_frames: data.validation.len(),
            heldout_frames: data.heldout.len(),
            train_tasks: uploads::task_counts(&data.train),
            segmentation: p.segmentation.clone(),
            epoch_losses: local
                .as_ref()
                .map(|l| l.epoch_losses.clone())
                .unwrap_or_default(),
            selection: local.as_ref().and_then(|l| l.selection.clone()),
            offline: local
                .as_ref()
                .map(|l| l.offline.clone())
                .unwrap_or_else(crate::pipeline::evaluation::empty_report),
            closed_loop: local.and_then(|l| l.closed_loop),
            policy_path: self.local.policy_path.clone(),
            generator: p.generator.clone(),
            bundle_frames,
            labels: p.labels.clone(),
            labels_answered: p.labels.iter().map(|l| l.frames).sum(),
            parl: p.fine_tune.as_ref().map(|f| ParlScores {
                fine_tune_losses: f.epoch_losses.clone(),
                selection: f.selection.clone(),
                rehearsal_frames: f.rehearsal_frames,
                assisted_before_fine_tune: f.assisted_before_fine_tune.clone(),
                offline: f.offline.clone(),
                closed_loop: f.closed_loop.clone(),
                policy_path: self.dir.join(fine_tune::PARL_POLICY_FILE),
            }),
            uploads: p.uploads.clone(),
            downloads: p.downloads.clone(),
            resumed: self.local.resumed.clone(),
            seconds: p.seconds.clone(),
        }
    }
}
