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
//! the scored ones). The same sets and rules are then applied to the class-colour score
//! (`parl_dat::class_colours`, fitted on the robot's training frames): the share of a
//! painting's pixels whose colour fits their class in the robot's real frames.

use anyhow::Result;
use candle_core::{Device, Module, Tensor};
use clap::Args;
use parl_dat::class_colours::{self, ClassColours, share};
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

/// Pixels a class must cover in a map for the class-balanced score to judge it.
const BALANCED_MIN_PIXELS: u64 = 32;

/// The class-colour score of each image of `images` (n, 3, h, w) under its
/// map: the share of pixels in style, or its class-balanced mean.
fn colour_scores(
    model: &ClassColours,
    images: &Tensor,
    maps: &[&[u8]],
    balanced: bool,
) -> Result<Vec<f32>> {
    let flat: Vec<f32> = images.flatten_all()?.to_vec1()?;
    let per_image = flat.len() / maps.len().max(1);
    flat.chunks(per_image)
        .zip(maps)
        .map(|(rgb, map)| {
            if !balanced {
                return Ok(model.score(rgb, map)?);
            }
            // Every class that covers enough of the map weighs alike.
            let shares: Vec<f32> = model
                .class_counts(rgb, map)?
                .iter()
                .filter(|c| c.judged >= BALANCED_MIN_PIXELS)
                .map(|c| share(c.in_style, c.judged))
                .collect();
            Ok(shares.iter().sum::<f32>() / shares.len().max(1) as f32)
        })
        .collect()
}

/// The `q` quantile of a set's scores (NaN for an empty set).
fn quantile(scores: &[f32], q: f32) -> f32 {
    class_colours::quantile(scores, q).unwrap_or(f32::NAN)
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
    let train_images = world::images(&train, &dev)?;
    let data = TensorSource::new(vec![
        world::conditions(&train, NUM_CLASSES, &dev)?,
        train_images.clone(),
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
    let calib_real = Judged {
        name: "calibration: real validation frames",
        good: true,
        cond: calib_cond.clone(),
        images: world::images(calib, &dev)?,
        maps: maps(calib),
    };
    let calib_painted = Judged {
        name: "calibration: paintings of validation maps",
        good: true,
        images: paint(&trainer, &calib_cond)?,
        cond: calib_cond,
        maps: maps(calib),
    };

    let cond = world::conditions(scored, NUM_CLASSES, &dev)?;
    let painted = paint(&trainer, &cond)?;
    let noise = (&painted + (painted.randn_like(0., args.noise as f64)?))?.clamp(-1f32, 1f32)?;
    let n = scored.len();
    let shuffled: Vec<u32> = (0..n).map(|i| ((i + n / 2) % n) as u32).collect();
    let shuffled_cond = cond.index_select(&Tensor::new(shuffled.as_slice(), &dev)?, 0)?;
    let scored_maps = maps(scored);
    let shuffled_maps = shuffled.iter().map(|&i| scored_maps[i as usize]).collect();
    let judged = |name, good, cond: &Tensor, images, maps| Judged {
        name,
        good,
        cond: cond.clone(),
        images,
        maps,
    };
    let sets = vec![
        judged(
            "real held-out frames",
            true,
            &cond,
            world::images(scored, &dev)?,
            scored_maps.clone(),
        ),
        judged(
            "paintings of held-out maps",
            true,
            &cond,
            painted.clone(),
            scored_maps.clone(),
        ),
        judged(
            "paintings + noise",
            false,
            &cond,
            noise,
            scored_maps.clone(),
        ),
        judged(
            "maps in the other robot's colours",
            false,
            &cond,
            class_mean_painting(&peer, scored, &dev)?,
            scored_maps,
        ),
        judged(
            "the other robot's real frames",
            false,
            &world::conditions(&peer, NUM_CLASSES, &dev)?,
            world::images(&peer, &dev)?,
            maps(&peer),
        ),
        judged(
            "paintings under a shuffled map",
            false,
            &shuffled_cond,
            painted,
            shuffled_maps,
        ),
    ];

    // The same images and maps, scored by D_j and by the class colours.
    let d_scores = |set: &Judged| score(&trainer, &set.cond, &set.images);
    scored_tables(
        report,
        "D_j's scores (mean patch output)",
        "D_j",
        &calib_real,
        &calib_painted,
        &sets,
        d_scores,
    )?;

    let train_values: Vec<f32> = train_images.flatten_all()?.to_vec1()?;
    let colours = ClassColours::fit(
        train_values
            .chunks(train_values.len() / train.len().max(1))
            .zip(maps(&train)),
    )?;
    for (variant, balanced) in [
        ("share of pixels in style", false),
        ("class-balanced", true),
    ] {
        scored_tables(
            report,
            &format!("Class-colour scores ({variant})"),
            &format!("Class colours ({variant})"),
            &calib_real,
            &calib_painted,
            &sets,
            |set: &Judged| colour_scores(&colours, &set.images, &set.maps, balanced),
        )?;
    }
    Ok(())
}

/// Each frame's semantic map.
fn maps(frames: &[Frame]) -> Vec<&[u8]> {
    frames
        .iter()
        .map(|fr| fr.semantic.as_raw().as_slice())
        .collect()
}

/// One scored set: images, the condition D_j sees them under, and the maps
/// the class colours judge them under.
struct Judged<'a> {
    name: &'a str,
    /// Whether a filter should keep it.
    good: bool,
    cond: Tensor,
    images: Tensor,
    maps: Vec<&'a [u8]>,
}

/// One scorer's distribution table and threshold-rule table over the
/// calibration sets and the scored ones.
fn scored_tables(
    report: &mut Report,
    distribution_title: &str,
    scorer: &str,
    calib_real: &Judged,
    calib_painted: &Judged,
    sets: &[Judged],
    score: impl Fn(&Judged) -> Result<Vec<f32>>,
) -> Result<()> {
    let calib_real = score(calib_real)?;
    let calib_painted = score(calib_painted)?;
    let sets = sets
        .iter()
        .map(|set| Ok((set.name, set.good, score(set)?)))
        .collect::<Result<Vec<_>>>()?;
    distribution_table(
        report,
        distribution_title,
        &calib_real,
        &calib_painted,
        &sets,
    );
    rule_table(
        report,
        &format!("{scorer}: share kept (score ≥ threshold)"),
        &calib_real,
        &calib_painted,
        &sets,
    );
    Ok(())
}

/// Mean and quantiles of every set's scores, calibration sets first.
fn distribution_table(
    report: &mut Report,
    title: &str,
    calib_real: &[f32],
    calib_painted: &[f32],
    sets: &[(&str, bool, Vec<f32>)],
) {
    let mut dist = Table::new(title, &["set", "good", "mean", "5 %", "50 %", "95 %"]);
    for (name, good, s) in [
        ("calibration: real validation frames", true, calib_real),
        (
            "calibration: paintings of validation maps",
            true,
            calib_painted,
        ),
    ]
    .into_iter()
    .chain(sets.iter().map(|(n, g, s)| (*n, *g, s.as_slice())))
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
}

/// The share of every set each threshold rule keeps: a quantile of the
/// robot's real validation frames' scores or of its own paintings'.
fn rule_table(
    report: &mut Report,
    title: &str,
    calib_real: &[f32],
    calib_painted: &[f32],
    sets: &[(&str, bool, Vec<f32>)],
) {
    let mut header = vec!["rule", "threshold"];
    header.extend(sets.iter().map(|(n, _, _)| *n));
    let mut rules = Table::new(title, &header);
    for (base, reference) in [("real", calib_real), ("painted", calib_painted)] {
        for q in [0.05f32, 0.1, 0.15, 0.2] {
            let t = quantile(reference, q);
            let mut row = vec![format!("{:.0} % quantile of {base}", q * 100.), f(t, 3)];
            row.extend(sets.iter().map(|(_, _, s)| f(share_at_least(s, t), 2)));
            rules.row(row);
        }
    }
    report.table(&rules);
}
