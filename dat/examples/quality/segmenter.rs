//! Segmenter: trained on world frames (semantic ground truth from the renderer) of some
//! environments, measured on held-out frames of those and of another environment.

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Module, Tensor};
use clap::Args;
use parl_dat::encoding::{IGNORE, image_to_rgb8};
use parl_dat::optim::AdamConfig;
use parl_dat::segmenter::{SegmenterConfig, cross_entropy_ignoring};
use parl_dat::train::TensorSource;
use parl_dat::train::segmenter::SegmenterTrainer;
use parl_sim::classes::{CLASSES, NUM_CLASSES};
use parl_sim::frames::Frame;

use crate::epoch::train_epoch;
use crate::report::{Report, Table, f, grid, palette_image, rgb_image, save_png};
use crate::world::{self, H, W};

#[derive(Debug, Args)]
pub struct SegmenterArgs {
    /// Environments whose frames it trains on.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "suburb,downtown,mountain"
    )]
    pub train_envs: Vec<String>,
    /// Environments it never sees in training, measured as well.
    #[arg(long, value_delimiter = ',', default_value = "harbour")]
    pub other_envs: Vec<String>,
    /// Training frames per training environment.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Held-out frames per environment (other worlds of the same recording process).
    #[arg(long, default_value_t = 60)]
    pub eval_frames: usize,
    #[arg(long, default_value_t = 8)]
    pub epochs: usize,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[arg(long, default_value_t = 2e-3)]
    pub lr: f64,
    /// `tiny`, `two_core` or `paper` segmenter geometry.
    #[arg(long, default_value = "two_core")]
    pub preset: String,
}

/// Intersections and unions per class, accumulated over a whole set (Cityscapes' mIoU).
#[derive(Debug, Clone)]
pub struct IouCounts {
    inter: Vec<u64>,
    union: Vec<u64>,
    target: Vec<u64>,
    correct: u64,
    valid: u64,
}

impl IouCounts {
    pub fn new(num_classes: usize) -> Self {
        Self {
            inter: vec![0; num_classes],
            union: vec![0; num_classes],
            target: vec![0; num_classes],
            correct: 0,
            valid: 0,
        }
    }

    pub fn add(&mut self, pred: &[u8], target: &[u8]) {
        let n = self.inter.len();
        for (&p, &t) in pred.iter().zip(target) {
            if t == IGNORE || t as usize >= n {
                continue;
            }
            let (p, t) = (p as usize, t as usize);
            self.valid += 1;
            self.target[t] += 1;
            self.union[t] += 1;
            if p == t {
                self.inter[t] += 1;
                self.correct += 1;
            } else if p < n {
                self.union[p] += 1;
            }
        }
    }

    /// IoU of class `c`, `None` where the ground truth never shows it.
    pub fn iou(&self, c: usize) -> Option<f32> {
        (self.target[c] > 0).then(|| self.inter[c] as f32 / self.union[c] as f32)
    }

    /// Mean IoU over the classes the ground truth shows.
    pub fn miou(&self) -> f32 {
        let v: Vec<f32> = (0..self.inter.len()).filter_map(|c| self.iou(c)).collect();
        v.iter().sum::<f32>() / v.len().max(1) as f32
    }

    pub fn pixel_accuracy(&self) -> f32 {
        self.correct as f32 / self.valid.max(1) as f32
    }

    /// Share of valid ground-truth pixels of class `c`.
    pub fn frequency(&self, c: usize) -> f32 {
        self.target[c] as f32 / self.valid.max(1) as f32
    }
}

struct EvalSet {
    name: String,
    frames: Vec<Frame>,
    images: Tensor,
}

fn evaluate(trainer: &SegmenterTrainer, set: &EvalSet) -> Result<(IouCounts, Vec<Vec<u8>>)> {
    let mut counts = IouCounts::new(NUM_CLASSES);
    let mut preds = Vec::with_capacity(set.frames.len());
    let n = set.frames.len();
    for start in (0..n).step_by(16) {
        let len = 16.min(n - start);
        let p = trainer.net().predict(&set.images.narrow(0, start, len)?)?;
        for (k, pred) in p.into_iter().enumerate() {
            counts.add(&pred, set.frames[start + k].semantic.as_raw());
            preds.push(pred);
        }
    }
    Ok((counts, preds))
}

pub fn run(args: &SegmenterArgs, seed: u64, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let t0 = Instant::now();
    let mut train = Vec::new();
    for (i, name) in args.train_envs.iter().enumerate() {
        train.extend(world::train_frames(
            &world::env(name)?,
            seed + i as u64,
            args.frames,
        ));
    }
    let mut sets = Vec::new();
    for (i, name) in args.train_envs.iter().chain(&args.other_envs).enumerate() {
        let frames = world::heldout_frames(&world::env(name)?, seed + i as u64, args.eval_frames);
        let images = world::images(&frames, &dev)?;
        sets.push(EvalSet {
            name: name.clone(),
            frames,
            images,
        });
    }
    let data = TensorSource::new(vec![
        world::images(&train, &dev)?,
        world::labels(&train, &dev)?,
    ])?;
    report.note(&format!(
        "segmenter `{}` preset at {H}×{W}: {} training frames ({} per environment of {:?}), \
         {} held-out frames per environment (other worlds), {} epochs, batch {}, Adam lr {}; \
         data recorded in {:.1} s",
        args.preset,
        train.len(),
        args.frames,
        args.train_envs,
        args.eval_frames,
        args.epochs,
        args.batch,
        args.lr,
        t0.elapsed().as_secs_f32()
    ));
    let cfg: SegmenterConfig = parl_dat::Config::preset(&args.preset)?.segmenter;
    let mut trainer =
        SegmenterTrainer::new(&cfg, AdamConfig::default().with_lr(args.lr), seed, &dev)?;
    let own = args.train_envs.len();
    let mut per_epoch = Table::new(
        "Segmenter training (held-out mIoU over the training environments' held-out frames)",
        &[
            "epoch",
            "train cross-entropy",
            "held-out cross-entropy",
            "held-out mIoU",
            "s",
        ],
    );
    let t_train = Instant::now();
    for epoch in 0..args.epochs {
        let (losses, secs) = train_epoch(&mut trainer, &data, args.batch, seed, epoch)?;
        let ce = losses
            .and_then(|h| h.get("cross_entropy"))
            .unwrap_or(f32::NAN);
        let mut counts = IouCounts::new(NUM_CLASSES);
        let mut held_ce = 0f32;
        for s in &sets[..own] {
            let (c, _) = evaluate(&trainer, s)?;
            merge(&mut counts, &c);
            let logits =
                trainer
                    .net()
                    .forward(&s.images.narrow(0, 0, s.frames.len().min(16))?)?;
            let labels = world::labels(&s.frames[..s.frames.len().min(16)], &dev)?;
            held_ce += cross_entropy_ignoring(&logits, &labels)?.to_scalar::<f32>()? / own as f32;
        }
        per_epoch.row(vec![
            (epoch + 1).to_string(),
            f(ce, 4),
            f(held_ce, 4),
            f(counts.miou(), 3),
            f(secs, 1),
        ]);
        println!(
            "epoch {}: ce {ce:.4}, held-out mIoU {:.3} ({secs:.1} s)",
            epoch + 1,
            counts.miou()
        );
    }
    let train_secs = t_train.elapsed().as_secs_f32();
    report.table(&per_epoch);
    report.note(&format!(
        "training took {train_secs:.0} s ({:.1} frames/s)\n",
        (args.epochs * train.len()) as f32 / train_secs
    ));

    let mut results = Vec::new();
    for s in &sets {
        results.push(evaluate(&trainer, s)?);
    }
    let mut summary = Table::new(
        "Segmenter on held-out frames",
        &[
            "environment",
            "in training",
            "frames",
            "mIoU",
            "pixel accuracy",
        ],
    );
    for (i, (s, (c, _))) in sets.iter().zip(&results).enumerate() {
        summary.row(vec![
            s.name.clone(),
            if i < own { "yes" } else { "no" }.into(),
            s.frames.len().to_string(),
            f(c.miou(), 3),
            f(c.pixel_accuracy(), 3),
        ]);
    }
    report.table(&summary);

    let mut header: Vec<String> = vec!["class".into()];
    for s in &sets {
        header.push(format!("{} IoU (share of px)", s.name));
    }
    let header: Vec<&str> = header.iter().map(String::as_str).collect();
    let mut per_class = Table::new(
        "Per-class IoU on held-out frames (– : class absent)",
        &header,
    );
    for (c, class) in CLASSES.iter().enumerate() {
        if results.iter().all(|(r, _)| r.iou(c).is_none()) {
            continue;
        }
        let mut row = vec![class.name.to_string()];
        for (r, _) in &results {
            row.push(match r.iou(c) {
                Some(v) => format!("{v:.3} ({:.1} %)", 100. * r.frequency(c)),
                None => "–".into(),
            });
        }
        per_class.row(row);
    }
    report.table(&per_class);

    // Two held-out frames per environment: frame | ground truth | prediction.
    let mut rows = Vec::new();
    for (s, (_, preds)) in sets.iter().zip(&results) {
        for k in [0, s.frames.len() / 2] {
            let fr = &s.frames[k];
            let img = s.images.get(k)?;
            rows.push(vec![
                rgb_image(image_to_rgb8(&img)?, H, W)?,
                palette_image(fr.semantic.as_raw(), H, W),
                palette_image(&preds[k], H, W),
            ]);
        }
    }
    let path = report.out().join("segmenter.png");
    save_png(&grid(&rows), &path)?;
    report.note(&format!(
        "image: `{}` (rows: two held-out frames per environment in the order above; columns: frame | ground truth | prediction)",
        path.display()
    ));
    Ok(())
}

fn merge(into: &mut IouCounts, c: &IouCounts) {
    for k in 0..into.inter.len() {
        into.inter[k] += c.inter[k];
        into.union[k] += c.union[k];
        into.target[k] += c.target[k];
    }
    into.correct += c.correct;
    into.valid += c.valid;
}
