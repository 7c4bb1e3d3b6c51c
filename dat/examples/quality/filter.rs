//! Quality filter: does a robot's discriminator D_j, with a threshold calibrated on its own
//! data, keep good paintings in its style and reject degraded ones (issue 19, "A filter that
//! filters")? G_j = H_j ∘ E and D_j train on one environment; D_j then scores
//!
//! * real held-out frames and the generator's paintings of their maps (good);
//! * the paintings plus Gaussian noise (degraded: noise);
//! * the maps painted in another environment's colours (class-mean painter) and that
//!   environment's real frames with their own maps (degraded: another robot's style);
//! * the paintings under another frame's map (degraded: shuffled map);
//!
//! and every threshold rule is applied: a quantile of D_j's scores on the robot's real
//! validation frames, or on its own paintings of its validation maps (both sets disjoint from
//! the scored ones).

use anyhow::Result;
use candle_core::{Device, Module, Tensor};
use clap::Args;
use parl_dat::train::TensorSource;
use parl_dat::train::gan::GanTrainer;
use parl_sim::classes::NUM_CLASSES;
use parl_sim::frames::Frame;

use crate::epoch::train_epoch;
use crate::report::{Report, Table, f};
use crate::world::{self, H, W};

#[derive(Debug, Args)]
pub struct FilterArgs {
    #[arg(long, default_value = "tiny")]
    pub preset: String,
    /// The robot whose style is filtered.
    #[arg(long, default_value = "downtown")]
    pub env: String,
    /// The peer whose style counts as "another robot's".
    #[arg(long, default_value = "suburb")]
    pub other: String,
    #[arg(long, default_value_t = 1000)]
    pub frames: usize,
    #[arg(long, default_value_t = 3)]
    pub epochs: usize,
    /// Frames of each scored and each calibration set.
    #[arg(long, default_value_t = 100)]
    pub eval_frames: usize,
    /// Standard deviation of the added noise ([−1, 1] units).
    #[arg(long, default_value_t = 0.3)]
    pub noise: f32,
}

fn batched(n: usize, mut f: impl FnMut(usize, usize) -> Result<Tensor>) -> Result<Tensor> {
    let mut out = Vec::new();
    for start in (0..n).step_by(16) {
        out.push(f(start, 16.min(n - start))?);
    }
    Ok(Tensor::cat(&out, 0)?)
}

fn paint(trainer: &GanTrainer, cond: &Tensor) -> Result<Tensor> {
    batched(cond.dim(0)?, |s, l| {
        Ok(trainer.generator().forward(&cond.narrow(0, s, l)?)?)
    })
}

fn score(trainer: &GanTrainer, cond: &Tensor, image: &Tensor) -> Result<Vec<f32>> {
    Ok(batched(cond.dim(0)?, |s, l| {
        Ok(trainer
            .discriminator()
            .score(&cond.narrow(0, s, l)?, &image.narrow(0, s, l)?)?)
    })?
    .to_vec1()?)
}

/// Every pixel painted with its class's mean colour in `style` frames.
fn class_mean_painting(style: &[Frame], maps: &[Frame], dev: &Device) -> Result<Tensor> {
    let mut sum = vec![[0f64; 3]; 256];
    let mut count = vec![0f64; 256];
    for fr in style {
        for (c, px) in fr.semantic.as_raw().iter().zip(fr.rgb.pixels()) {
            for (s, &v) in sum[*c as usize].iter_mut().zip(&px.0) {
                *s += f64::from(v);
            }
            count[*c as usize] += 1.;
        }
    }
    // Mean colour per class in [−1, 1], mid-grey for a class the style lacks.
    let mean: Vec<[f32; 3]> = sum
        .iter()
        .zip(&count)
        .map(|(s, &n)| {
            s.map(|v| {
                if n > 0. {
                    (v / n / 127.5 - 1.) as f32
                } else {
                    0.
                }
            })
        })
        .collect();
    let mut v = Vec::with_capacity(maps.len() * 3 * H * W);
    let mean = &mean;
    for fr in maps {
        let classes = fr.semantic.as_raw();
        v.extend((0..3).flat_map(|k| classes.iter().map(move |&c| mean[c as usize][k])));
    }
    Ok(Tensor::from_vec(v, (maps.len(), 3, H, W), dev)?)
}

fn quantile(scores: &[f32], q: f32) -> f32 {
    let mut s = scores.to_vec();
    s.sort_by(f32::total_cmp);
    let i = ((s.len() as f32 - 1.) * q).round() as usize;
    s[i.min(s.len() - 1)]
}

fn share_at_least(scores: &[f32], t: f32) -> f32 {
    scores.iter().filter(|&&s| s >= t).count() as f32 / scores.len().max(1) as f32
}

pub fn run(args: &FilterArgs, seed: u64, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let env = world::env(&args.env)?;
    let other = world::env(&args.other)?;
    let cfg = parl_dat::Config::preset(&args.preset)?.at_resolution(H, W);
    let train = world::train_frames(&env, seed, args.frames);
    let held = world::heldout_frames(&env, seed, 2 * args.eval_frames);
    let (calib, scored) = held.split_at(args.eval_frames);
    let peer = world::heldout_frames(&other, seed, args.eval_frames);
    let data = TensorSource::new(vec![
        world::conditions(&train, NUM_CLASSES, &dev)?,
        world::images(&train, &dev)?,
    ])?;
    let mut trainer = GanTrainer::new(&cfg.generator, &cfg.discriminator, &cfg.gan, seed, &dev)?;
    for epoch in 0..args.epochs {
        let (_, secs) = train_epoch(&mut trainer, &data, 1, seed, epoch)?;
        println!("epoch {}: {secs:.0} s", epoch + 1);
    }
    report.note(&format!(
        "`{}` preset (ngf {}, {} residual blocks, D ndf {}), {H}×{W}; G_j, D_j trained on {} \
         frames of `{}`, {} epochs, batch 1; {} frames per scored and calibration set; noise σ {}",
        args.preset,
        cfg.generator.ngf,
        cfg.generator.n_blocks,
        cfg.discriminator.ndf,
        train.len(),
        args.env,
        args.epochs,
        args.eval_frames,
        args.noise,
    ));

    let calib_cond = world::conditions(calib, NUM_CLASSES, &dev)?;
    let calib_real = score(&trainer, &calib_cond, &world::images(calib, &dev)?)?;
    let calib_painted = score(&trainer, &calib_cond, &paint(&trainer, &calib_cond)?)?;

    let cond = world::conditions(scored, NUM_CLASSES, &dev)?;
    let painted = paint(&trainer, &cond)?;
    let noise = (&painted + (painted.randn_like(0., args.noise as f64)?))?.clamp(-1f32, 1f32)?;
    let n = scored.len();
    let shuffled: Vec<u32> = (0..n).map(|i| ((i + n / 2) % n) as u32).collect();
    let shuffled_cond = cond.index_select(&Tensor::new(shuffled.as_slice(), &dev)?, 0)?;
    let peer_cond = world::conditions(&peer, NUM_CLASSES, &dev)?;
    let sets: Vec<(&str, bool, Vec<f32>)> = vec![
        (
            "real held-out frames",
            true,
            score(&trainer, &cond, &world::images(scored, &dev)?)?,
        ),
        (
            "paintings of held-out maps",
            true,
            score(&trainer, &cond, &painted)?,
        ),
        ("paintings + noise", false, score(&trainer, &cond, &noise)?),
        (
            "maps in the other robot's colours",
            false,
            score(&trainer, &cond, &class_mean_painting(&peer, scored, &dev)?)?,
        ),
        (
            "the other robot's real frames",
            false,
            score(&trainer, &peer_cond, &world::images(&peer, &dev)?)?,
        ),
        (
            "paintings under a shuffled map",
            false,
            score(&trainer, &shuffled_cond, &painted)?,
        ),
    ];

    let mut dist = Table::new(
        "D_j's scores (mean patch output)",
        &["set", "good", "mean", "5 %", "50 %", "95 %"],
    );
    for (name, good, s) in [
        ("calibration: real validation frames", true, &calib_real),
        (
            "calibration: paintings of validation maps",
            true,
            &calib_painted,
        ),
    ]
    .into_iter()
    .chain(sets.iter().map(|(n, g, s)| (*n, *g, s)))
    {
        dist.row(vec![
            name.into(),
            good.to_string(),
            f(s.iter().sum::<f32>() / s.len() as f32, 3),
            f(quantile(s, 0.05), 3),
            f(quantile(s, 0.5), 3),
            f(quantile(s, 0.95), 3),
        ]);
    }
    report.table(&dist);

    let mut header = vec!["rule", "threshold"];
    header.extend(sets.iter().map(|(n, _, _)| *n));
    let mut rules = Table::new("Share kept (score ≥ threshold)", &header);
    for (base, reference) in [("real", &calib_real), ("painted", &calib_painted)] {
        for q in [0.05f32, 0.1, 0.2] {
            let t = quantile(reference, q);
            let mut row = vec![format!("{} % quantile of {base}", q * 100.), f(t, 3)];
            row.extend(sets.iter().map(|(_, _, s)| f(share_at_least(s, t), 2)));
            rules.row(row);
        }
    }
    report.table(&rules);
    Ok(())
}
