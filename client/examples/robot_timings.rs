//! How long one robot's compute steps take with the tiny preset at 64×128
//! (the demo's size): local IL, one generator sub-round (1 local epoch) on
//! 200 and on 1000 frames, labelling 192 generated frames, fine-tuning.
//! No server: the same functions the work loop calls, timed directly.
//!
//! `cargo run --release -p parl-client --example robot_timings -- [il_epochs] [fine_tune_epochs]`

use std::time::Instant;

use anyhow::Result;
use parl_client::pipeline::generator::{
    GeneratorTraining, PairSource, new_trainer, train_sub_round,
};
use parl_client::pipeline::labelling::label_frames;
use parl_client::pipeline::training::{TrainedPolicy, TrainingConfig};
use parl_dat::checkpoint::parameters_of;
use parl_sim::dataset::Sample;
use parl_sim::frames::{RecordingConfig, record};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let il_epochs: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(3);
    let ft_epochs: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(2);
    let model = parl_dat::Config::preset("tiny")?.at_resolution(64, 128);
    model.validate()?;
    let env = parl_sim::environments::by_name("suburb").ok_or_else(|| anyhow::anyhow!("env"))?;
    let cfg = RecordingConfig {
        height: 64,
        width: 128,
        ..RecordingConfig::default()
    };
    let t = Instant::now();
    let frames: Vec<Sample> = record(&env, 1, 1000, cfg)
        .into_iter()
        .map(Sample::from)
        .collect();
    println!("record 1000 frames: {:.1} s", t.elapsed().as_secs_f64());
    let dir = tempfile::tempdir()?;

    for n in [200, 1000] {
        let training = TrainingConfig {
            epochs: il_epochs,
            batch_size: 16,
            ..TrainingConfig::default()
        };
        let t = Instant::now();
        let policy = TrainedPolicy::train(
            &frames[..n],
            &model.policy,
            &training,
            &dir.path().join(format!("il-{n}")),
            &mut |_, _| {},
        )?;
        println!(
            "local IL, {n} frames x {il_epochs} epochs: {:.1} s",
            t.elapsed().as_secs_f64()
        );

        let pairs = PairSource::new(&frames[..n], model.num_classes, 64, 128)?;
        let e0 = parameters_of(new_trainer(&model, 7)?.encoder_vars())?;
        let generator = GeneratorTraining {
            batch_size: 8,
            seed: 0,
            progress: false,
        };
        let t = Instant::now();
        let (_, losses) = train_sub_round(
            &model,
            &pairs,
            &e0,
            &dir.path().join(format!("gen-{n}")),
            0,
            None,
            1,
            &generator,
            &mut |_, _| {},
        )?;
        println!(
            "generator sub-round, {n} frames x 1 epoch (batch 8): {:.1} s (l1 {:.3})",
            t.elapsed().as_secs_f64(),
            losses.l1
        );

        let images: Vec<_> = frames[..192].iter().map(|s| s.rgb.clone()).collect();
        let t = Instant::now();
        let labels = label_frames(policy.net(), &policy.config, &images, &mut |_| {})?;
        println!(
            "labelling {} frames: {:.2} s",
            labels.len(),
            t.elapsed().as_secs_f64()
        );

        let initial = parameters_of(policy.trainer.vars())?;
        let training = TrainingConfig {
            epochs: ft_epochs,
            batch_size: 16,
            ..TrainingConfig::default()
        };
        let t = Instant::now();
        TrainedPolicy::fine_tune(
            &frames[..n],
            &model.policy,
            &training,
            &initial,
            &dir.path().join(format!("ft-{n}")),
            &mut |_, _| {},
        )?;
        println!(
            "fine-tuning, {n} frames x {ft_epochs} epochs: {:.1} s",
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
