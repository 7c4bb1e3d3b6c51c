//! The robot's labelling policy (design, "A round", step 7): its local IL
//! policy adapted to the painted version of its own style, which is what it
//! labels.
//!
//! Why: a labeller sees the cloud's paintings E_final ∘ H_i(map), not camera
//! frames, and the local policy is far less accurate on them. Measured on
//! the default demo (seed 0), against the true torque of each augmented
//! map's source frame: suburb's local policy, MAE ≈ 0.005 on its own real
//! straight/turn frames, answered with MAE 0.055 on its own maps painted in
//! its own style; the aggregated labels had MAE 0.052, barely better than
//! answering 0.5 everywhere (0.064). The robot holds exactly the pairs that
//! close this gap: its own maps, which it paints with the same E_final ∘ H_i
//! the cloud uses, and its own frames' torques. So before labelling it
//! fine-tunes a copy of its local policy on its real frames plus their
//! paintings; the local IL policy itself (the baseline) is left unchanged.

use std::path::Path;

use candle_core::{Device, Module};
use image::RgbImage;
use parl_dat::checkpoint::ParameterSet;
use parl_dat::encoding::{generator_input_batch, image_to_rgb8};
use parl_dat::generator::Generator;
use parl_dat::policy::PolicyConfig;
use parl_sim::dataset::Sample;

use super::data::DataError;
use super::training::{TrainedPolicy, TrainingConfig};

/// The labelling policy's file in the round directory.
pub const LABELLER_FILE: &str = "labeller_policy.safetensors";

/// Maps painted per forward pass.
const PAINT_BATCH: usize = 8;

/// Every sample with maps and a torque, painted by `generator`: the same
/// torque, the generated frame in place of the camera frame, no maps.
pub fn paint_own(
    generator: &Generator,
    samples: &[Sample],
    num_classes: usize,
    height: usize,
    width: usize,
) -> Result<Vec<Sample>, DataError> {
    let device = Device::Cpu;
    let usable: Vec<&Sample> = samples
        .iter()
        .filter(|s| s.semantic.is_some() && s.instance.is_some() && s.torque.is_some())
        .collect();
    let mut out = Vec::with_capacity(usable.len());
    for batch in usable.chunks(PAINT_BATCH) {
        let maps: Vec<(&[u8], &[u16])> = batch
            .iter()
            .filter_map(|s| {
                Some((
                    s.semantic.as_ref()?.as_raw().as_slice(),
                    s.instance.as_ref()?.as_raw().as_slice(),
                ))
            })
            .collect();
        let cond = generator_input_batch(&maps, height, width, num_classes, &device)?;
        let frames = generator.forward(&cond)?;
        for (i, s) in batch.iter().enumerate() {
            let rgb = image_to_rgb8(&frames.get(i)?)?;
            let rgb = RgbImage::from_raw(width as u32, height as u32, rgb).ok_or_else(|| {
                DataError::Tensor(parl_dat::Error::Input(format!(
                    "painted frame {i} is not {height}x{width} RGB"
                )))
            })?;
            out.push(Sample {
                name: format!("{}@painted", s.name),
                rgb,
                semantic: None,
                instance: None,
                torque: s.torque,
                task: s.task,
                environment: s.environment.clone(),
            });
        }
    }
    Ok(out)
}

/// The labelling policy: `local` fine-tuned on the robot's real frames and
/// their paintings together (real frames keep it anchored to the true
/// scene; paintings teach it the look it will label).
pub fn train_labeller(
    local: &ParameterSet,
    config: &PolicyConfig,
    real: &[Sample],
    painted: &[Sample],
    training: &TrainingConfig,
    checkpoint: &Path,
) -> Result<TrainedPolicy, DataError> {
    let mut on_epoch = |epoch: usize, mse: f32| {
        tracing::debug!(epoch, mse, "labeller epoch");
    };
    TrainedPolicy::fine_tune(
        real.iter().chain(painted),
        config,
        training,
        local,
        checkpoint,
        &mut on_epoch,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use parl_sim::frames::{RecordingConfig, record};

    fn samples(n: usize) -> Vec<Sample> {
        let env = parl_sim::environments::by_name("suburb").expect("built-in environment");
        let cfg = RecordingConfig {
            height: 16,
            width: 32,
            ..RecordingConfig::default()
        };
        record(&env, 3, n, cfg)
            .into_iter()
            .map(Sample::from)
            .collect()
    }

    #[test]
    fn paints_every_mapped_frame_keeping_its_torque() -> anyhow::Result<()> {
        let model = parl_dat::Config::tiny();
        let trainer = super::super::generator::new_trainer(&model, 4)?;
        let mut own = samples(3);
        own[1].semantic = None;
        let painted = paint_own(trainer.generator(), &own, model.num_classes, 16, 32)?;
        assert_eq!(painted.len(), 2, "the frame without maps is not painted");
        assert_eq!(painted[1].torque, own[2].torque);
        assert_eq!(painted[1].size(), (16, 32));
        assert!(painted.iter().all(|p| p.semantic.is_none()));
        assert_ne!(
            painted[0].rgb, own[0].rgb,
            "a painting, not the camera frame"
        );

        let local = TrainedPolicy::train(
            &own,
            &model.policy,
            &TrainingConfig {
                epochs: 1,
                batch_size: 2,
                ..TrainingConfig::default()
            },
            &tempfile::tempdir()?.path().join("local"),
            &mut |_, _| {},
        )?;
        let params = parl_dat::checkpoint::parameters_of(local.trainer.vars())?;
        let dir = tempfile::tempdir()?;
        let labeller = train_labeller(
            &params,
            &model.policy,
            &own,
            &painted,
            &TrainingConfig {
                epochs: 1,
                batch_size: 2,
                ..TrainingConfig::default()
            },
            &dir.path().join("labeller"),
        )?;
        assert_eq!(labeller.epoch_losses.len(), 1);
        let before = local.net().predict(&candle_core::Tensor::zeros(
            (1, 3, 16, 32),
            candle_core::DType::F32,
            &Device::Cpu,
        )?)?;
        let after = labeller.net().predict(&candle_core::Tensor::zeros(
            (1, 3, 16, 32),
            candle_core::DType::F32,
            &Device::Cpu,
        )?)?;
        assert_ne!(
            before, after,
            "the labeller moved away from the local policy"
        );
        Ok(())
    }
}
