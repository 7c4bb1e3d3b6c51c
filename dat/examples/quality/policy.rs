//! Policy: PilotNet (`two_core` preset at 64×128, as the demo's robots use it) trained on one
//! environment's frames; torque MAE on held-out frames of that environment and of every other.

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor};
use clap::Args;
use parl_dat::augment::ColorJitter;
use parl_dat::optim::AdamConfig;
use parl_dat::policy::PolicyConfig;
use parl_dat::train::TensorSource;
use parl_dat::train::policy::PolicyTrainer;
use parl_sim::environments::ENVIRONMENT_NAMES;
use parl_sim::frames::Frame;
use parl_sim::world::Task;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::epoch::train_epoch;
use crate::report::{Report, Table, f};
use crate::world::{self, H, W};

#[derive(Debug, Args)]
pub struct PolicyArgs {
    #[arg(long, default_value = "suburb")]
    pub env: String,
    #[arg(long, default_value_t = 2000)]
    pub frames: usize,
    /// Held-out recorded frames per environment (other worlds, same recording process).
    #[arg(long, default_value_t = 300)]
    pub eval_frames: usize,
    /// Frames per task type of each environment's balanced evaluation set (the demo's held-out set).
    #[arg(long, default_value_t = 40)]
    pub per_task: usize,
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Adds the mirror image of every training frame with torque 1 − t.
    #[arg(long)]
    pub flip: bool,
    /// Adds this many colour-jittered copies of every training frame.
    #[arg(long, default_value_t = 0)]
    pub jitter_copies: usize,
}

struct EvalSet {
    env: String,
    kind: &'static str,
    frames: Vec<Frame>,
    data: TensorSource,
}

fn source(frames: &[Frame], dev: &Device) -> Result<TensorSource> {
    Ok(TensorSource::new(vec![
        world::images(frames, dev)?,
        world::torques(frames, dev)?,
    ])?)
}

/// Per-frame |prediction − label|.
fn abs_errors(trainer: &PolicyTrainer, set: &EvalSet) -> Result<Vec<f32>> {
    let n = set.frames.len();
    let idx: Vec<usize> = (0..n).collect();
    let mut out = Vec::with_capacity(n);
    for chunk in idx.chunks(64) {
        use parl_dat::train::BatchSource;
        let b = set.data.batch(chunk)?;
        let pred = trainer.net().predict(&b[0])?;
        let label = b[1].to_vec1::<f32>()?;
        out.extend(pred.iter().zip(&label).map(|(p, l)| (p - l).abs()));
    }
    Ok(out)
}

fn mean(v: impl Iterator<Item = f32>) -> f32 {
    let (s, n) = v.fold((0f64, 0usize), |(s, n), x| (s + x as f64, n + 1));
    (s / n.max(1) as f64) as f32
}

fn augmented(frames: &[Frame], args: &PolicyArgs, seed: u64, dev: &Device) -> Result<TensorSource> {
    let images = world::images(frames, dev)?;
    let torques = world::torques(frames, dev)?;
    let mut xs = vec![images.clone()];
    let mut ys = vec![torques.clone()];
    if args.flip {
        xs.push(images.flip(&[3])?);
        ys.push(torques.affine(-1., 1.)?);
    }
    let jitter = ColorJitter::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x717);
    for _ in 0..args.jitter_copies {
        let copies = (0..frames.len())
            .map(|i| Ok(jitter.apply(&images.get(i)?, &mut rng)?))
            .collect::<Result<Vec<_>>>()?;
        xs.push(Tensor::stack(&copies, 0)?);
        ys.push(torques.clone());
    }
    Ok(TensorSource::new(vec![
        Tensor::cat(&xs, 0)?,
        Tensor::cat(&ys, 0)?,
    ])?)
}

pub fn run(args: &PolicyArgs, seed: u64, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let env = world::env(&args.env)?;
    let t0 = Instant::now();
    let train = world::train_frames(&env, seed, args.frames);
    let data = augmented(&train, args, seed, &dev)?;
    let mut sets = Vec::new();
    let mut envs: Vec<&str> = vec![args.env.as_str()];
    envs.extend(ENVIRONMENT_NAMES.iter().filter(|e| **e != args.env));
    for name in &envs {
        let e = world::env(name)?;
        let held = world::heldout_frames(&e, seed, args.eval_frames);
        let bal = world::balanced_frames(&e, seed, args.per_task);
        for (kind, frames) in [("recorded", held), ("balanced", bal)] {
            let data = source(&frames, &dev)?;
            sets.push(EvalSet {
                env: name.to_string(),
                kind,
                frames,
                data,
            });
        }
    }
    let own_train = EvalSet {
        env: args.env.clone(),
        kind: "training",
        data: source(&train, &dev)?,
        frames: train,
    };
    let mean_t = mean(own_train.frames.iter().map(|f| f.torque));
    let sd = |fr: &[Frame]| {
        let m = mean(fr.iter().map(|f| f.torque));
        mean(fr.iter().map(|f| (f.torque - m).powi(2))).sqrt()
    };
    report.note(&format!(
        "PilotNet (`two_core` policy at {H}×{W}, as `policy_for_resolution` gives the demo), \
         trained on {} frames of `{}` ({} samples after augmentation: flip {}, jitter copies {}), \
         {} epochs, batch {}, Adam lr {}; held-out per environment: {} recorded frames (other \
         worlds) and a balanced set of {} per task; data prepared in {:.0} s. Training torque \
         mean {mean_t:.4}, std {:.4}.",
        own_train.frames.len(),
        args.env,
        parl_dat::train::BatchSource::len(&data),
        args.flip,
        args.jitter_copies,
        args.epochs,
        args.batch,
        args.lr,
        args.eval_frames,
        args.per_task,
        t0.elapsed().as_secs_f32(),
        sd(&own_train.frames),
    ));
    let cfg = PolicyConfig {
        height: H,
        width: W,
        ..PolicyConfig::two_core()
    };
    let mut trainer = PolicyTrainer::new(&cfg, AdamConfig::default().with_lr(args.lr), seed, &dev)?;
    let mut table = Table::new(
        &format!("Policy training on `{}`", args.env),
        &[
            "epoch",
            "train MSE",
            "train MAE",
            "held-out MAE (recorded)",
            "held-out MAE (balanced)",
            "s",
        ],
    );
    let t_train = Instant::now();
    for epoch in 0..args.epochs {
        let (losses, secs) = train_epoch(&mut trainer, &data, args.batch, seed, epoch)?;
        let mse = losses.and_then(|h| h.get("mse")).unwrap_or(f32::NAN);
        let tr = mean(abs_errors(&trainer, &own_train)?.into_iter());
        let rec = mean(abs_errors(&trainer, &sets[0])?.into_iter());
        let bal = mean(abs_errors(&trainer, &sets[1])?.into_iter());
        table.row(vec![
            (epoch + 1).to_string(),
            f(mse, 5),
            f(tr, 4),
            f(rec, 4),
            f(bal, 4),
            f(secs, 0),
        ]);
        println!(
            "epoch {}: mse {mse:.5} train MAE {tr:.4} held-out {rec:.4} / balanced {bal:.4} ({secs:.0} s)",
            epoch + 1
        );
    }
    let secs = t_train.elapsed().as_secs_f32();
    report.table(&table);
    report.note(&format!("training took {secs:.0} s\n"));

    let mut summary = Table::new(
        &format!(
            "Torque MAE of the `{}` policy per environment (constant = always the training mean torque)",
            args.env
        ),
        &[
            "environment",
            "set",
            "frames",
            "label std",
            "constant MAE",
            "policy MAE",
            "turn",
            "obstacle",
            "straight",
        ],
    );
    for s in &sets {
        let err = abs_errors(&trainer, s)?;
        let by_task = |t: Task| {
            let v: Vec<f32> = s
                .frames
                .iter()
                .zip(&err)
                .filter(|(f, _)| f.task == t)
                .map(|(_, e)| *e)
                .collect();
            if v.is_empty() {
                "–".to_string()
            } else {
                format!("{:.4} ({})", mean(v.iter().copied()), v.len())
            }
        };
        summary.row(vec![
            if s.env == args.env {
                format!("**{}** (own)", s.env)
            } else {
                s.env.clone()
            },
            s.kind.to_string(),
            s.frames.len().to_string(),
            f(sd(&s.frames), 4),
            f(mean(s.frames.iter().map(|f| (f.torque - mean_t).abs())), 4),
            f(mean(err.iter().copied()), 4),
            by_task(Task::Turn),
            by_task(Task::Obstacle),
            by_task(Task::Straight),
        ]);
    }
    report.table(&summary);
    Ok(())
}
