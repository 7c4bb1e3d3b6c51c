//! Floors on what the networks learn from the world (`parl-sim`), at 16×32 so that they train
//! in seconds. Each floor is relative to a baseline that learns nothing (the majority class,
//! the mean torque), with a wide margin under what the tiny networks reach across seeds; the
//! measured numbers at 64×128 are in `docs/quality.md`.

use candle_core::{Device, Tensor};
use parl_dat::encoding::image_from_rgb8;
use parl_dat::optim::AdamConfig;
use parl_dat::policy::PolicyConfig;
use parl_dat::segmenter::{SegmenterConfig, mean_iou};
use parl_dat::train::policy::PolicyTrainer;
use parl_dat::train::segmenter::SegmenterTrainer;
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_sim::environments;
use parl_sim::frames::{Frame, RecordingConfig, record};

const H: usize = 16;
const W: usize = 32;

fn frames(env: &str, seed: u64, n: usize, steps_per_frame: usize) -> Vec<Frame> {
    let env = environments::by_name(env).expect("built-in environment");
    let cfg = RecordingConfig {
        height: H as u32,
        width: W as u32,
        steps_per_frame,
        // Short drives, so that a set holds drives in both lanes (they
        // alternate) and a policy is not tested on a lane it never drove.
        drive_length: 200.0,
        ..RecordingConfig::default()
    };
    record(&env, seed, n, cfg)
}

fn images(frames: &[Frame]) -> Tensor {
    let items: Vec<Tensor> = frames
        .iter()
        .map(|f| image_from_rgb8(f.rgb.as_raw(), H, W, &Device::Cpu).expect("frame"))
        .collect();
    Tensor::stack(&items, 0).expect("stack")
}

fn mean(v: impl Iterator<Item = f32>) -> f32 {
    let (s, n) = v.fold((0f32, 0usize), |(s, n), x| (s + x, n + 1));
    s / n.max(1) as f32
}

fn loop_cfg(epochs: usize, batch_size: usize) -> LoopConfig {
    LoopConfig {
        epochs,
        batch_size,
        seed: 0,
        progress: false,
    }
}

/// The segmenter, trained on world frames, labels held-out frames of other worlds far better
/// than the majority class does.
#[test]
fn segmenter_learns_the_world_classes() -> anyhow::Result<()> {
    let train = frames("suburb", 1, 48, 6);
    let held = frames("suburb", 99, 16, 9);
    let labels: Vec<u32> = train
        .iter()
        .flat_map(|f| f.semantic.as_raw().iter().map(|&c| c as u32))
        .collect();
    let data = TensorSource::new(vec![
        images(&train),
        Tensor::from_vec(labels, (train.len(), H, W), &Device::Cpu)?,
    ])?;
    let cfg = SegmenterConfig::tiny();
    let mut t = SegmenterTrainer::new(&cfg, AdamConfig::default().with_lr(1e-2), 0, &Device::Cpu)?;
    run_epochs(&mut t, &data, &loop_cfg(25, 8), None)?;
    let pred = t.net().predict(&images(&held))?;
    let miou = mean(
        pred.iter()
            .zip(&held)
            .map(|(p, f)| mean_iou(p, f.semantic.as_raw(), 20)),
    );
    let majority = mean(held.iter().map(|f| {
        let sem = f.semantic.as_raw();
        let mut counts = [0usize; 256];
        sem.iter().for_each(|&c| counts[c as usize] += 1);
        let top = (0..20).max_by_key(|&c| counts[c]).unwrap_or(0) as u8;
        mean_iou(&vec![top; sem.len()], sem, 20)
    }));
    eprintln!("held-out mIoU {miou:.3}, majority class {majority:.3}");
    // Seeds 1–7 give 0.73–0.91 against a majority class of 0.03–0.04.
    assert!(
        miou > 5. * majority && miou > 0.5,
        "mIoU {miou} vs majority {majority}"
    );
    Ok(())
}

/// PilotNet, trained on one environment's frames, steers held-out frames of other worlds of
/// that environment much better than the mean torque does.
#[test]
fn policy_beats_the_mean_torque_on_held_out_world_frames() -> anyhow::Result<()> {
    let train = frames("suburb", 1, 240, 3);
    let held = frames("suburb", 99, 60, 9);
    let torques = |fr: &[Frame]| {
        Tensor::from_vec(
            fr.iter().map(|f| f.torque).collect(),
            fr.len(),
            &Device::Cpu,
        )
    };
    let data = TensorSource::new(vec![images(&train), torques(&train)?])?;
    let mut t = PolicyTrainer::new(
        &PolicyConfig::tiny(),
        AdamConfig::default(),
        0,
        &Device::Cpu,
    )?;
    run_epochs(&mut t, &data, &loop_cfg(15, 16), None)?;
    let held_src = TensorSource::new(vec![images(&held), torques(&held)?])?;
    let mae = t.mean_abs_error(&held_src, 32)?;
    let mean_t = mean(train.iter().map(|f| f.torque));
    let constant = mean(held.iter().map(|f| (f.torque - mean_t).abs()));
    eprintln!("held-out MAE {mae:.4}, constant {constant:.4}");
    // Training seeds 1, 2, 3, 5 give 0.48, 0.56, 0.68, 0.40 of the constant's error.
    assert!(mae < 0.75 * constant, "MAE {mae} vs constant {constant}");
    Ok(())
}

/// Planar (3, h, w) values in [−1, 1] of one frame.
fn values(frame: &Frame) -> Vec<f32> {
    image_from_rgb8(frame.rgb.as_raw(), H, W, &Device::Cpu)
        .and_then(|t| t.flatten_all().map_err(Into::into))
        .and_then(|t| t.to_vec1::<f32>().map_err(Into::into))
        .expect("frame")
}

/// Class colours fitted on one robot's frames take its other worlds' real frames as in style
/// and another robot's real frames, under their own maps, as not.
#[test]
fn class_colours_tell_a_robots_style_from_another_robots() -> anyhow::Result<()> {
    use parl_dat::class_colours::ClassColours;
    let train = frames("downtown", 1, 40, 6);
    let own = frames("downtown", 2, 20, 6);
    let other = frames("mountain", 2, 20, 6);
    let train_values: Vec<Vec<f32>> = train.iter().map(values).collect();
    let model = ClassColours::fit(
        train_values
            .iter()
            .zip(&train)
            .map(|(v, f)| (v.as_slice(), f.semantic.as_raw().as_slice())),
    )?;
    let score = |set: &[Frame]| -> anyhow::Result<f32> {
        let scores = set
            .iter()
            .map(|f| model.score(&values(f), f.semantic.as_raw()))
            .collect::<parl_dat::Result<Vec<f32>>>()?;
        Ok(mean(scores.into_iter()))
    };
    let (own, other) = (score(&own)?, score(&other)?);
    // At 64×128 (docs/quality.md) real frames score 0.99 and another robot's 0.00–0.16.
    assert!(own > 0.9, "own style's held-out frames scored {own}");
    assert!(other < 0.5, "another robot's frames scored {other}");
    Ok(())
}
