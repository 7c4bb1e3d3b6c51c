//! The robot's local steps, done once per round before any work item:
//! local IL (needed for labelling and as the baseline), its evaluation, and
//! maps for every training frame. A restarted robot takes them from the
//! progress file and the checkpoints instead of redoing them.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use parl_dat::checkpoint::{ParameterSet, validate_safetensors};
use parl_dat::policy::{PilotNet, PolicyConfig};

use super::data::RobotData;
use super::evaluation::{self, ClosedLoopScores, OfflineReport};
use super::progress::{LocalIlDone, Progress};
use super::segmentation::{SegmentationConfig, ensure_maps};
use super::training::{EpochSelection, TrainedPolicy};
use super::{PipelineConfig, PipelineError, Prepared, blocking, io};

/// The local policy's file in the round directory (the LOCAL_POLICY
/// artifact of UPLOAD_ARTIFACTS).
pub const LOCAL_POLICY_FILE: &str = "local_policy.safetensors";

/// Trains (or restores) local IL, evaluates it, and gives every training
/// frame maps; records each step in `progress`.
pub async fn prepare(
    name: &str,
    mut data: RobotData,
    cfg: &PipelineConfig,
    model: &Arc<parl_dat::Config>,
    dir: &Path,
    progress: &mut Progress,
) -> Result<Prepared, PipelineError> {
    let mut resumed = Vec::new();
    // Before anything uses the training frames, so that no step of the round
    // (maps, painting, labelling, training) sees the frames that choose the
    // policies' epochs.
    data.set_aside_validation();
    let data = Arc::new(data);
    let policy_path = dir.join(LOCAL_POLICY_FILE);
    let restored = match &progress.local_il {
        Some(done) if policy_path.exists() => Some(load_policy(
            &policy_path,
            &model.policy,
            done.epoch_losses.clone(),
            done.selection.clone(),
        )?),
        _ => None,
    };
    let policy = match restored {
        Some(policy) => {
            tracing::info!(robot = name, "local IL restored from the progress file");
            resumed.push("local_il".to_owned());
            policy
        }
        None => {
            let (policy, done) = train_and_evaluate(name, &data, cfg, model, dir, progress).await?;
            std::fs::write(&policy_path, policy.safetensors()?).map_err(io(&policy_path))?;
            progress.local_il = Some(done);
            progress.save(dir)?;
            policy
        }
    };

    let mut data = Arc::try_unwrap(data)
        .map_err(|_| PipelineError::Worker("robot data still shared after local IL".into()))?;
    let started = Instant::now();
    let had_segmentation = progress.segmentation.is_some();
    let seg_cfg = SegmentationConfig {
        epochs: cfg.segmenter_epochs,
        batch_size: cfg.training.batch_size,
        seed: cfg.training.seed,
        progress: cfg.training.progress,
    };
    let (data, segmentation) = {
        let (model, checkpoint, name) = (Arc::clone(model), dir.join("segmenter"), name.to_owned());
        blocking(move || {
            let mut on_epoch = |epoch: usize, loss: f32| {
                tracing::info!(robot = %name, epoch, of = seg_cfg.epochs, cross_entropy = loss, "segmenter epoch");
            };
            // Maps-only frames teach the segmenter too (and are brought to
            // the round's size with the rest).
            let steered = data.train.len();
            data.train.append(&mut data.maps_only);
            let done = ensure_maps(
                &mut data.train,
                &model.segmenter,
                model.height,
                model.width,
                &seg_cfg,
                &checkpoint,
                &mut on_epoch,
            );
            data.maps_only = data.train.split_off(steered);
            Ok((data, done?))
        })
        .await?
    };
    if let Some(done) = &segmentation {
        tracing::info!(
            robot = name,
            trained_on = done.trained_on,
            segmented = done.segmented,
            "maps predicted for frames recorded without them"
        );
        if had_segmentation {
            resumed.push("segmentation".to_owned());
        } else {
            progress.add_seconds("segmentation", started.elapsed().as_secs_f64());
        }
    }
    progress.segmentation = segmentation;
    progress.save(dir)?;
    Ok(Prepared {
        data: Arc::new(data),
        policy: Arc::new(policy),
        policy_path,
        resumed,
    })
}

async fn train_and_evaluate(
    name: &str,
    data: &Arc<RobotData>,
    cfg: &PipelineConfig,
    model: &Arc<parl_dat::Config>,
    dir: &Path,
    progress: &mut Progress,
) -> Result<(TrainedPolicy, LocalIlDone), PipelineError> {
    let started = Instant::now();
    let trained = {
        let (data, cfg, model, name) = (
            Arc::clone(data),
            cfg.clone(),
            Arc::clone(model),
            name.to_owned(),
        );
        let checkpoint = dir.join("local_il_checkpoint");
        blocking(move || {
            let mut on_epoch = |epoch: usize, mse: f32| {
                tracing::info!(robot = %name, epoch, of = cfg.training.epochs, mse, "local IL epoch");
            };
            Ok(TrainedPolicy::train_selecting(
                &data.train,
                &data.validation,
                &model.policy,
                &cfg.training,
                &checkpoint,
                &mut on_epoch,
            )?)
        })
        .await?
    };
    progress.add_seconds("local_il", started.elapsed().as_secs_f64());

    let started = Instant::now();
    let trained = Arc::new(trained);
    let (offline, closed_loop) = {
        let (data, cfg, trained) = (Arc::clone(data), cfg.clone(), Arc::clone(&trained));
        blocking(move || evaluate(&data, &cfg, trained.net(), &trained.config)).await?
    };
    progress.add_seconds("evaluate_local_il", started.elapsed().as_secs_f64());
    tracing::info!(
        robot = name,
        mae = offline.overall.mae,
        error_rate = offline.overall.error_rate,
        closed_loop_failure = closed_loop.as_ref().map(|c| c.overall_failure_rate),
        chosen_epoch = trained.selection.as_ref().map(|s| s.chosen_epoch),
        "evaluated local IL on held-out data"
    );
    let done = LocalIlDone {
        epoch_losses: trained.epoch_losses.clone(),
        selection: trained.selection.clone(),
        offline,
        closed_loop,
    };
    let trained = Arc::try_unwrap(trained)
        .map_err(|_| PipelineError::Worker("local policy still shared after evaluation".into()))?;
    Ok((trained, done))
}

/// Offline on the held-out split and, for world data, closed loop.
pub fn evaluate(
    data: &RobotData,
    cfg: &PipelineConfig,
    net: &PilotNet,
    policy: &PolicyConfig,
) -> Result<(OfflineReport, Option<ClosedLoopScores>), PipelineError> {
    let offline = evaluation::offline(net, policy, &data.heldout, cfg.error_threshold)?;
    let env = data
        .world_environment
        .as_deref()
        .and_then(parl_sim::environments::by_name);
    let closed_loop = match env {
        Some(env) if cfg.closed_loop_episodes > 0 => Some(evaluation::closed_loop(
            net,
            policy,
            &env,
            cfg.closed_loop_seed,
            cfg.closed_loop_episodes,
        )),
        _ => None,
    };
    Ok((offline, closed_loop))
}

/// A policy file checked against the round's policy shapes.
pub fn read_policy(path: &Path, config: &PolicyConfig) -> Result<ParameterSet, PipelineError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    Ok(validate_safetensors(
        &PilotNet::tensor_specs(config)?,
        &bytes,
    )?)
}

fn load_policy(
    path: &Path,
    config: &PolicyConfig,
    epoch_losses: Vec<f32>,
    selection: Option<EpochSelection>,
) -> Result<TrainedPolicy, PipelineError> {
    let params = read_policy(path, config)?;
    let mut policy = TrainedPolicy::from_parameters(config, &params, epoch_losses)?;
    policy.selection = selection;
    Ok(policy)
}
