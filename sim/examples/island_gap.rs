//! Are the data islands real? A camera-only policy (ridge regression from a
//! 16×32 RGB thumbnail to torque — no Candle in `sim`, so a linear model stands
//! in for the neural policy) is trained on each environment's own data and
//! tested on every environment's balanced evaluation set. Prints the mean
//! absolute torque error; off-diagonal entries above the diagonal mean a policy
//! does worse outside its own environment. A second table splits the error on
//! the own environment's evaluation set by task type: the situations that are
//! rare in an environment's data are where its own policy errs most.
//!
//! `cargo run --release -p parl-sim --example island_gap -- [TRAIN_FRAMES] [EVAL_PER_TASK]`
use image::imageops::{FilterType, resize};
use parl_sim::frames::{Frame, RecordingConfig, balanced_eval_set, record};
use parl_sim::world::Task;

const TH: u32 = 16;
const TW: u32 = 32;

fn features(f: &Frame) -> Vec<f64> {
    let small = resize(&f.rgb, TW, TH, FilterType::Triangle);
    let mut x: Vec<f64> = small.as_raw().iter().map(|&v| v as f64 / 255.0).collect();
    x.push(1.0);
    x
}

/// Solves (XᵀX + λI) w = Xᵀy by Cholesky.
fn ridge(xs: &[Vec<f64>], ys: &[f64], lambda: f64) -> Vec<f64> {
    let d = xs[0].len();
    let mut a = vec![0.0; d * d];
    let mut b = vec![0.0; d];
    for (x, y) in xs.iter().zip(ys) {
        for i in 0..d {
            b[i] += x[i] * y;
            for j in 0..=i {
                a[i * d + j] += x[i] * x[j];
            }
        }
    }
    for i in 0..d {
        a[i * d + i] += lambda;
    }
    // In-place Cholesky (lower triangle).
    for j in 0..d {
        let mut s = a[j * d + j];
        for k in 0..j {
            s -= a[j * d + k] * a[j * d + k];
        }
        let l = s.max(1e-12).sqrt();
        a[j * d + j] = l;
        for i in j + 1..d {
            let mut s = a[i * d + j];
            for k in 0..j {
                s -= a[i * d + k] * a[j * d + k];
            }
            a[i * d + j] = s / l;
        }
    }
    let mut z = vec![0.0; d];
    for i in 0..d {
        let s: f64 = (0..i).map(|k| a[i * d + k] * z[k]).sum();
        z[i] = (b[i] - s) / a[i * d + i];
    }
    let mut w = vec![0.0; d];
    for i in (0..d).rev() {
        let s: f64 = (i + 1..d).map(|k| a[k * d + i] * w[k]).sum();
        w[i] = (z[i] - s) / a[i * d + i];
    }
    w
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let train_n: usize = args.next().map_or(Ok(2000), |s| s.parse())?;
    let eval_per_task: usize = args.next().map_or(Ok(100), |s| s.parse())?;
    let envs = parl_sim::environments::all();
    let evals: Vec<Vec<Frame>> = envs
        .iter()
        .map(|e| balanced_eval_set(e, 77, eval_per_task, 64, 128))
        .collect();
    print!("| trained on \\ tested on |");
    for e in &envs {
        print!(" {} |", e.name);
    }
    println!("\n|---|{}", "---|".repeat(envs.len()));
    let mut own = Vec::new();
    for env in &envs {
        let frames = record(env, 1, train_n, RecordingConfig::default());
        let xs: Vec<Vec<f64>> = frames.iter().map(features).collect();
        let ys: Vec<f64> = frames.iter().map(|f| f.torque as f64).collect();
        let w = ridge(&xs, &ys, 1.0);
        let error = |f: &Frame| {
            let p: f64 = features(f).iter().zip(&w).map(|(a, b)| a * b).sum();
            (p.clamp(0.0, 1.0) - f.torque as f64).abs()
        };
        print!("| {} |", env.name);
        for (eval, other) in evals.iter().zip(&envs) {
            let mae = eval.iter().map(error).sum::<f64>() / eval.len() as f64;
            print!(" {mae:.3} |");
            if other.name == env.name {
                let per_task = Task::ALL.map(|t| {
                    let errs: Vec<f64> = eval.iter().filter(|f| f.task == t).map(error).collect();
                    errs.iter().sum::<f64>() / errs.len().max(1) as f64
                });
                own.push((env.name, per_task));
            }
        }
        println!();
    }
    println!("\n| own environment, per task | turn | obstacle | straight |\n|---|---|---|---|");
    for (name, [turn, obstacle, straight]) in own {
        println!("| {name} | {turn:.3} | {obstacle:.3} | {straight:.3} |");
    }
    Ok(())
}
