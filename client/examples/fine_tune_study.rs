//! Study of the fine-tuning's kept parameters on a finished `parl demo`:
//! re-runs one robot's FINE_TUNE (as `replay_fine_tune` does), keeps every
//! epoch's parameters, and prints validation / held-out MAE for several ways
//! of turning the run into one policy: the plain epochs (`a=1`), the
//! interpolations `(1 − a)·assisted + a·epoch` for every `a` of
//! `training::FINE_TUNE_MIXES` (`a=…` lines; WiSE-FT), exponential moving
//! averages of the weights per step (`sema<decay>` lines), and, for subsets
//! of the mixes, the candidate with the best validation score (`PICK` lines).
//! This is how `training::FINE_TUNE_MIXES` was chosen (on the validation
//! column only; docs/round.md).
//!
//! ```sh
//! cargo run --release -p parl-client --example fine_tune_study -- \
//!   $OUT/robots/$R $OUT/work/$R/round-1 /tmp/params.json \
//!   16 1e-3 SEED const|cos|lin OWN_REPEAT [REHEARSAL_SHARE]
//! ```
//!
//! (`params.json` as in `replay_fine_tune`'s header; SEED the robot's,
//! master × 1000 + i + 1; OWN_REPEAT copies of the own frames per epoch;
//! REHEARSAL_SHARE the share of rehearsal frames kept, default 1.)

use std::path::PathBuf;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use parl_client::pipeline::data::policy_tensors;
use parl_client::pipeline::evaluation;
use parl_client::pipeline::training::{FINE_TUNE_MIXES, TrainedPolicy, interpolate};
use parl_dat::checkpoint::{ParameterSet, assign, parameters_of};
use parl_dat::optim::AdamConfig;
use parl_dat::train::policy::PolicyTrainer;
use parl_dat::train::{LoopConfig, TensorSource, Trainer, run_epochs};

#[path = "common/fine_tune_inputs.rs"]
mod fine_tune_inputs;

use fine_tune_inputs::FineTuneInputs;

/// A policy trainer that also keeps per-step moving averages of its weights.
struct Ema {
    inner: PolicyTrainer,
    emas: Vec<(f64, ParameterSet)>,
}

impl Trainer for Ema {
    fn loss_names(&self) -> Vec<String> {
        self.inner.loss_names()
    }
    fn train_batch(&mut self, batch: &[Tensor]) -> parl_dat::Result<Vec<f32>> {
        let l = self.inner.train_batch(batch)?;
        let cur = parameters_of(self.inner.vars())?;
        for (d, e) in self.emas.iter_mut() {
            for (k, v) in e.iter_mut() {
                *v = ((v.clone() * *d)? + (cur[k].clone() * (1.0 - *d))?)?;
            }
        }
        Ok(l)
    }
    fn save_state(&self, dir: &std::path::Path) -> parl_dat::Result<()> {
        self.inner.save_state(dir)
    }
    fn load_state(&mut self, dir: &std::path::Path) -> parl_dat::Result<()> {
        self.inner.load_state(dir)
    }
}

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let usage = "fine_tune_study DATA_DIR ROUND_DIR PARAMS_JSON EPOCHS LR SEED const|cos|lin OWN_REPEAT [REHEARSAL_SHARE]";
    let arg = |i: usize| a.get(i).context(usage);
    let data_dir = PathBuf::from(arg(0)?);
    let round_dir = PathBuf::from(arg(1)?);
    let params_path = PathBuf::from(arg(2)?);
    let epochs: usize = arg(3)?.parse()?;
    let lr: f64 = arg(4)?.parse()?;
    let seed: u64 = arg(5)?.parse()?;
    let schedule = arg(6)?.clone();
    let own_repeat: usize = arg(7)?.parse()?;
    let reh_keep: f64 = a.get(8).map(|x| x.parse()).transpose()?.unwrap_or(1.0);

    let FineTuneInputs {
        data,
        model,
        assisted,
        rehearsed,
    } = fine_tune_inputs::load(&data_dir, &round_dir, &params_path)?;
    let (h, w) = data.train[0].size();
    let nkeep = (rehearsed.len() as f64 * reh_keep) as usize;
    let rehearsed: Vec<_> = rehearsed.into_iter().take(nkeep).collect();
    let mut samples = Vec::new();
    for _ in 0..own_repeat {
        samples.extend(data.train.iter());
    }
    samples.extend(rehearsed.iter());
    println!(
        "own {} val {} reh {} epochs {epochs} lr {lr} {schedule} own_repeat {own_repeat}",
        data.train.len(),
        data.validation.len(),
        rehearsed.len()
    );
    let device = Device::Cpu;
    let (frames, torques) = policy_tensors(samples, h as usize, w as usize, &device)?;
    let source = TensorSource::new(vec![frames, torques])?;
    let trainer = PolicyTrainer::new(
        &model.policy,
        AdamConfig {
            lr,
            ..AdamConfig::default()
        },
        seed,
        &device,
    )?;
    assign(trainer.vars(), &assisted, "init")?;
    let init = parameters_of(trainer.vars())?;
    let decays = [0.99f64, 0.995, 0.998];
    let mut trainer = Ema {
        inner: trainer,
        emas: decays.iter().map(|&d| (d, init.clone())).collect(),
    };
    let mut step_emas: Vec<Vec<(usize, ParameterSet)>> =
        decays.iter().map(|_| vec![(0, init.clone())]).collect();
    let dir = tempfile::tempdir()?;
    let mut snaps: Vec<ParameterSet> = vec![parameters_of(trainer.inner.vars())?];
    for epoch in 1..=epochs {
        let f = (epoch - 1) as f64 / epochs as f64;
        let this_lr = match schedule.as_str() {
            "cos" => lr * 0.5 * (1.0 + (std::f64::consts::PI * f).cos()),
            "lin" => lr * (1.0 - f),
            _ => lr,
        };
        trainer.inner.set_learning_rate(this_lr);
        let cfg = LoopConfig {
            epochs: epoch,
            batch_size: 16,
            seed,
            progress: false,
        };
        // run_epochs reloads the state from the checkpoint; lr is not in it.
        run_epochs(&mut trainer, &source, &cfg, Some(dir.path()))?;
        snaps.push(parameters_of(trainer.inner.vars())?);
        for (i, (_, e)) in trainer.emas.iter().enumerate() {
            step_emas[i].push((epoch, e.clone()));
        }
    }
    let score = |p: &ParameterSet| -> Result<(f32, f32, String)> {
        let pol = TrainedPolicy::from_parameters(&model.policy, p, Vec::new())?;
        let v = evaluation::offline(pol.net(), &model.policy, &data.validation, 0.1)?;
        let t = evaluation::offline(pol.net(), &model.policy, &data.heldout, 0.1)?;
        let per: Vec<String> = t
            .per_task
            .iter()
            .map(|(k, s)| format!("{k}={:.4}", s.mae))
            .collect();
        Ok((evaluation::balanced_mae(&v), t.overall.mae, per.join(" ")))
    };
    let mut all: Vec<(f32, usize, f32, f32, String)> = Vec::new();
    let (v0, t0, p0) = score(&snaps[0])?;
    all.push((0.0, 0, v0, t0, p0));
    for e in 1..=epochs {
        for a in FINE_TUNE_MIXES {
            let (v, t, per) = score(&interpolate(&snaps[0], &snaps[e], a)?)?;
            all.push((a, e, v, t, per));
        }
    }
    for a in FINE_TUNE_MIXES {
        let line: Vec<String> = all
            .iter()
            .filter(|x| x.0 == a)
            .map(|x| format!("{}:{:.4}/{:.4}", x.1, x.2, x.3))
            .collect();
        println!("a={a}: {}", line.join(" "));
    }
    for (decay, emas) in decays.iter().zip(&step_emas) {
        let line = emas[1..]
            .iter()
            .map(|(e, p)| {
                let (v, t, _) = score(p)?;
                Ok(format!("{e}:{v:.4}/{t:.4}"))
            })
            .collect::<Result<Vec<_>>>()?;
        println!("sema{decay}: {}", line.join(" "));
    }
    let pick = |name: &str, set: &[f32]| {
        let b = all
            .iter()
            .filter(|x| x.1 == 0 || set.contains(&x.0))
            .min_by(|x, y| x.2.total_cmp(&y.2))
            .expect("some");
        println!(
            "PICK {name:>24}: a={} e{} val {:.4} heldout {:.4} [{}]",
            b.0, b.1, b.2, b.3, b.4
        );
    };
    pick("raw", &[1.0]);
    pick("1,.8", &[1.0, 0.8]);
    pick("1,.5", &[1.0, 0.5]);
    pick("1,.9,.8,.7", &[1.0, 0.9, 0.8, 0.7]);
    pick("1,.8,.6", &[1.0, 0.8, 0.6]);
    pick("all", &FINE_TUNE_MIXES);
    Ok(())
}
