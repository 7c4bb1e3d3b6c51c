//! Generator: G = H ∘ E trained against the multi-scale discriminators on one environment's
//! (map → frame) pairs; L1 on held-out maps per epoch, against two non-learned painters, and a
//! visual grid (semantic map → generated → real).

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Module, Tensor};
use clap::Args;
use parl_dat::encoding::image_to_rgb8;
use parl_dat::train::TensorSource;
use parl_dat::train::gan::GanTrainer;
use parl_sim::classes::NUM_CLASSES;
use parl_sim::frames::Frame;

use crate::epoch::train_epoch;
use crate::report::{Report, Table, f, grid, palette_image, rgb_image, save_png};
use crate::world::{self, H, W};

#[derive(Debug, Args)]
pub struct GeneratorArgs {
    /// `tiny` or `two_core` (generator and discriminator geometry; the frames stay 64×128).
    #[arg(long, default_value = "tiny")]
    pub preset: String,
    #[arg(long, default_value = "suburb")]
    pub env: String,
    /// Training (map, frame) pairs.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Held-out maps (other worlds of the same environment).
    #[arg(long, default_value_t = 32)]
    pub eval_frames: usize,
    #[arg(long, default_value_t = 5)]
    pub epochs: usize,
    /// Pix2PixHD trains with batch 1.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Columns of the visual grid.
    #[arg(long, default_value_t = 4)]
    pub grid_columns: usize,
}

/// Mean |a − b| in [−1, 1] units.
fn l1(a: &Tensor, b: &Tensor) -> Result<f32> {
    Ok((a - b)?.abs()?.mean_all()?.to_scalar::<f32>()?)
}

fn generate(trainer: &GanTrainer, cond: &Tensor) -> Result<Tensor> {
    let n = cond.dim(0)?;
    let mut out = Vec::new();
    for start in (0..n).step_by(8) {
        let len = 8.min(n - start);
        out.push(trainer.generator().forward(&cond.narrow(0, start, len)?)?);
    }
    Ok(Tensor::cat(&out, 0)?)
}

/// Paints every pixel with its class's mean training colour: what a generator that learned
/// only the class → colour mapping, and no texture or shading, would reach.
fn class_mean_painter(train: &[Frame], eval: &[Frame], dev: &Device) -> Result<Tensor> {
    let mut sum = vec![[0f64; 3]; 256];
    let mut count = vec![0u64; 256];
    let mut all = [0f64; 3];
    for fr in train {
        for (c, px) in fr.semantic.as_raw().iter().zip(fr.rgb.pixels()) {
            for k in 0..3 {
                sum[*c as usize][k] += px.0[k] as f64;
                all[k] += px.0[k] as f64;
            }
            count[*c as usize] += 1;
        }
    }
    let total: u64 = count.iter().sum();
    let mean = |c: usize, k: usize| {
        if count[c] > 0 {
            sum[c][k] / count[c] as f64
        } else {
            all[k] / total.max(1) as f64
        }
    };
    let mut v = Vec::with_capacity(eval.len() * 3 * H * W);
    for fr in eval {
        let sem = fr.semantic.as_raw();
        for k in 0..3 {
            v.extend(
                sem.iter()
                    .map(|&c| (mean(c as usize, k) / 127.5 - 1.) as f32),
            );
        }
    }
    Ok(Tensor::from_vec(v, (eval.len(), 3, H, W), dev)?)
}

pub fn run(args: &GeneratorArgs, seed: u64, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let env = world::env(&args.env)?;
    let cfg = parl_dat::Config::preset(&args.preset)?.at_resolution(H, W);
    cfg.generator.check_resolution(H, W)?;
    let train = world::train_frames(&env, seed, args.frames);
    let eval = world::heldout_frames(&env, seed, args.eval_frames);
    let train_cond = world::conditions(&train, NUM_CLASSES, &dev)?;
    let train_real = world::images(&train, &dev)?;
    let eval_cond = world::conditions(&eval, NUM_CLASSES, &dev)?;
    let eval_real = world::images(&eval, &dev)?;
    let data = TensorSource::new(vec![train_cond, train_real.clone()])?;
    let painter = l1(&class_mean_painter(&train, &eval, &dev)?, &eval_real)?;
    let mean_frame = l1(
        &train_real
            .mean_keepdim(0)?
            .broadcast_as(eval_real.shape())?,
        &eval_real,
    )?;
    report.note(&format!(
        "generator + 3-scale discriminators, `{}` preset (ngf {}, {} down-samplings, {} residual \
         blocks; D ndf {}), {H}×{W}, `{}`: {} training pairs, {} held-out maps (other worlds), \
         batch {}, Adam lr {} β1 {}, λ_FM {}",
        args.preset,
        cfg.generator.ngf,
        cfg.generator.n_downsampling,
        cfg.generator.n_blocks,
        cfg.discriminator.ndf,
        args.env,
        train.len(),
        eval.len(),
        args.batch,
        cfg.gan.adam.lr,
        cfg.gan.adam.beta1,
        cfg.gan.lambda_fm,
    ));
    report.note(&format!(
        "reference L1 on the held-out frames ([−1, 1] units; ×127.5 for 8-bit levels): \
         mean training frame {mean_frame:.4}, class-mean painter {painter:.4}\n"
    ));
    let mut trainer = GanTrainer::new(&cfg.generator, &cfg.discriminator, &cfg.gan, seed, &dev)?;
    let mut table = Table::new(
        "Generator training (means over the epoch's steps; held-out L1 after the epoch)",
        &[
            "epoch",
            "D real",
            "D fake",
            "G GAN",
            "G FM",
            "train L1",
            "held-out L1",
            "s",
        ],
    );
    let untrained = l1(&generate(&trainer, &eval_cond)?, &eval_real)?;
    table.row(vec![
        "0".into(),
        "".into(),
        "".into(),
        "".into(),
        "".into(),
        "".into(),
        f(untrained, 4),
        "".into(),
    ]);
    let t_train = Instant::now();
    for epoch in 0..args.epochs {
        let (losses, secs) = train_epoch(&mut trainer, &data, args.batch, seed, epoch)?;
        let h = losses.map(|h| h.values).unwrap_or_default();
        let held = l1(&generate(&trainer, &eval_cond)?, &eval_real)?;
        let g = |k: &str| f(h.get(k).copied().unwrap_or(f32::NAN), 4);
        table.row(vec![
            (epoch + 1).to_string(),
            g("d_real"),
            g("d_fake"),
            g("g_gan"),
            g("g_fm"),
            g("l1"),
            f(held, 4),
            f(secs, 0),
        ]);
        println!("epoch {}: held-out L1 {held:.4} ({secs:.0} s)", epoch + 1);
    }
    let secs = t_train.elapsed().as_secs_f32();
    report.table(&table);
    let steps = args.epochs * train.len().div_ceil(args.batch);
    report.note(&format!(
        "training took {secs:.0} s: {steps} steps, {:.2} steps/s\n",
        steps as f32 / secs
    ));

    let fake = generate(&trainer, &eval_cond)?;
    let cols = args.grid_columns.min(eval.len()).max(1);
    let pick: Vec<usize> = (0..cols).map(|k| k * eval.len() / cols).collect();
    let mut rows = vec![Vec::new(), Vec::new(), Vec::new()];
    for &k in &pick {
        rows[0].push(palette_image(eval[k].semantic.as_raw(), H, W));
        rows[1].push(rgb_image(image_to_rgb8(&fake.get(k)?)?, H, W)?);
        rows[2].push(eval[k].rgb.clone());
    }
    let path = report
        .out()
        .join(format!("generator_{}_{}.png", args.preset, args.env));
    save_png(&grid(&rows), &path)?;
    report.note(&format!(
        "image: `{}` (rows: held-out semantic map → generated → real; held-out maps {pick:?})",
        path.display()
    ));
    Ok(())
}
