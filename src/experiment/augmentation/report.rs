//! The study as Markdown tables and PNG charts: per target robot one table
//! (a row per method), the style classifier's own accuracy, and bar charts of
//! the downstream error and of the samples' quality, plus a grid of one
//! input's samples per method.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::{GenericImage, Rgb, RgbImage};

use super::downstream::Stat;
use super::methods::Method;
use super::{AugmentationStudy, ExampleRow, TargetStudy};
use crate::demo::charts::grouped_bars;

/// Task types in column order.
const TASKS: [&str; 3] = ["turn", "obstacle", "straight"];

fn opt(v: Option<f32>) -> String {
    v.map_or_else(|| "–".into(), |v| format!("{v:.2}"))
}

fn stat(s: Option<&Stat>) -> String {
    match s {
        Some(s) if s.mean.is_finite() => format!("{:.3} ± {:.3}", s.mean, s.std),
        _ => "–".into(),
    }
}

fn target_table(out: &mut String, t: &TargetStudy) {
    let _ = writeln!(
        out,
        "### {}: {} of its {} training frames, {} held-out frames\n",
        t.robot, t.inputs, t.train_frames, t.heldout_frames
    );
    let _ = writeln!(
        out,
        "{} of the {} inputs had their map augmented by the round (semantic edits exist only \
         for those). Quality filter: {} ≥ {:.3}.\n",
        t.inputs_augmented, t.inputs, t.judge, t.threshold
    );
    out.push_str(
        "| method | samples / input | new instances / input | pass rate | mean score \
         | style fidelity | samples trained on | torque MAE | error rate | turn | obstacle \
         | straight | labels |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in &t.rows {
        let d = &r.downstream;
        let reference = r.method == Method::NoAugmentation;
        let quality = |v: Option<f32>| {
            if reference {
                format!("({})", opt(v))
            } else {
                opt(v)
            }
        };
        let _ = writeln!(
            out,
            "| {} | {:.2} | {:.2} | {} | {} | {} | {} + {} | {} | {} | {} | {} | {} | {} |",
            r.method.name(),
            r.samples_per_input,
            r.inserted_per_input,
            quality(r.pass_rate),
            quality(r.mean_score),
            quality(r.fidelity),
            t.inputs,
            r.trained_samples,
            stat(Some(&d.mae)),
            stat(Some(&d.error_rate)),
            stat(d.task_error_rate.get(TASKS[0])),
            stat(d.task_error_rate.get(TASKS[1])),
            stat(d.task_error_rate.get(TASKS[2])),
            r.method.label_source(),
        );
    }
    out.push('\n');
    let shifts: Vec<String> = t
        .rows
        .iter()
        .filter_map(|r| {
            Some(format!(
                "{}: {:.3} ({} samples unlabelled: their map was dropped by the farm)",
                r.method.name(),
                r.label_shift?,
                r.unlabelled
            ))
        })
        .collect();
    if !shifts.is_empty() {
        let _ = writeln!(
            out,
            "Mean |LABEL_SET label − the input's own label| of samples with inserted \
             instances — {}.\n",
            shifts.join("; ")
        );
    }
}

/// The study as a Markdown section.
pub fn markdown(study: &AugmentationStudy) -> String {
    let mut out = String::new();
    let s = &study.sizes;
    let p = &s.policy;
    out.push_str("## Augmentation (the paper's Tables I and III, measured)\n\n");
    let _ = writeln!(
        out,
        "Round {} ({} networks, {}×{} frames, filter threshold {}), robots {}; seed {}, {} \
         sizes; {:.1} s.\n",
        study.round_id,
        study.model_preset,
        study.height,
        study.width,
        study.threshold,
        study.robots.join(", "),
        study.seed,
        if study.quick { "quick" } else { "full" },
        study.seconds
    );
    let _ = writeln!(
        out,
        "A target robot keeps {:.0} % of its training frames (the *inputs*, taken first among \
         the frames whose maps the round augmented). Each method makes samples of the inputs; a \
         PilotNet of the round's geometry is trained on inputs + samples for about {} steps \
         (batch {}, Adam lr {}) and scored on the robot's held-out set; mean ± std over seeds \
         {:?}. An error is |torque error| > {}. Colour jitter and crop make {} copies per \
         input and are not filtered; DAT keeps only images its discriminator passes, as the \
         round does. The round's H_j and D_j were trained on all of each robot's frames: only \
         the policy is short of data.\n",
        s.scarce_fraction * 100.,
        p.steps,
        p.batch_size,
        p.learning_rate,
        p.seeds,
        p.error_threshold,
        s.copies
    );
    let c = &study.classifier;
    let per_robot: Vec<String> = study
        .robots
        .iter()
        .zip(&c.heldout_per_robot)
        .map(|(r, a)| format!("{r} {a:.2}"))
        .collect();
    let _ = writeln!(
        out,
        "**Style classifier** (PilotNet convolutions, {}-way output, {} epochs on {:?} real \
         frames {}): accuracy on held-out real frames {:.2} ({}); chance is \
         {:.2}. *Style fidelity* is its accuracy at recognising the intended robot in a \
         method's samples; *pass rate* the share of samples the intended robot's \
         quality filter keeps (and their mean score): its class colours against its \
         calibrated threshold, or its discriminator against the round's {} where it uploaded \
         no filter (each table names which). In the reference row they are of real frames \
         (the filter on the inputs, fidelity on held-out frames).\n",
        study.robots.len(),
        c.epochs,
        c.train_frames,
        if c.reference_frames {
            "of each robot's environment, task-balanced and driven by no robot"
        } else {
            "per robot, its own training frames (data from outside the built-in world)"
        },
        c.heldout_accuracy,
        per_robot.join(", "),
        1. / study.robots.len().max(1) as f32,
        study.threshold
    );
    for t in &study.targets {
        target_table(&mut out, t);
    }
    if let Some(t) = study.targets.first() {
        let rows: Vec<&str> = t.examples.iter().map(|r| r.label.as_str()).collect();
        let _ = writeln!(
            out,
            "`augmentation_samples.png`: one input of {} and its samples, one row each: {}.\n",
            t.robot,
            rows.join(", ")
        );
    }
    out
}

/// Mean over targets of `pick` per method, in [`Method::ALL`] order.
fn per_method(
    study: &AugmentationStudy,
    pick: impl Fn(&super::MethodRow) -> Option<f32>,
) -> Vec<f32> {
    Method::ALL
        .iter()
        .map(|m| {
            let v: Vec<f32> = study
                .targets
                .iter()
                .flat_map(|t| t.rows.iter().filter(|r| r.method == *m))
                .filter_map(&pick)
                .filter(|v| v.is_finite())
                .collect();
            if v.is_empty() {
                0.
            } else {
                v.iter().sum::<f32>() / v.len() as f32
            }
        })
        .collect()
}

/// Pixels between grid cells.
const GAP: u32 = 2;

/// One row per method, the example input's samples side by side.
fn sample_grid(rows: &[ExampleRow]) -> Option<RgbImage> {
    let first = rows.first()?.images.first()?;
    let (w, h) = first.dimensions();
    let cols = rows.iter().map(|r| r.images.len()).max().unwrap_or(1) as u32;
    let mut grid = RgbImage::from_pixel(
        GAP + cols * (w + GAP),
        GAP + rows.len() as u32 * (h + GAP),
        Rgb([255, 255, 255]),
    );
    for (r, row) in rows.iter().enumerate() {
        for (c, img) in row.images.iter().enumerate() {
            if img.dimensions() == (w, h) {
                // In bounds: the grid is sized for every cell.
                let _ = grid.copy_from(img, GAP + c as u32 * (w + GAP), GAP + r as u32 * (h + GAP));
            }
        }
    }
    Some(grid)
}

/// Writes the charts into `dir`; returns their paths.
pub fn charts(study: &AugmentationStudy, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let methods: Vec<String> = Method::ALL.iter().map(|m| m.name().to_owned()).collect();
    let mut written = Vec::new();

    let path = dir.join("augmentation_mae.png");
    let series: Vec<(String, Vec<f32>)> = study
        .targets
        .iter()
        .map(|t| {
            let v = Method::ALL
                .iter()
                .map(|m| {
                    t.rows
                        .iter()
                        .find(|r| r.method == *m)
                        .map_or(0., |r| r.downstream.mae.mean)
                })
                .collect();
            (t.robot.clone(), v)
        })
        .collect();
    grouped_bars(
        &path,
        "Held-out torque MAE of the data-poor robot's policy",
        "torque MAE",
        &methods,
        &series,
    )?;
    written.push(path);

    let path = dir.join("augmentation_error_rate.png");
    let series: Vec<(String, Vec<f32>)> = TASKS
        .iter()
        .map(|task| {
            (
                (*task).to_owned(),
                per_method(study, |r| {
                    r.downstream.task_error_rate.get(*task).map(|s| s.mean)
                }),
            )
        })
        .collect();
    grouped_bars(
        &path,
        "Held-out error rate per task type (mean over target robots)",
        "error rate",
        &methods,
        &series,
    )?;
    written.push(path);

    let path = dir.join("augmentation_quality.png");
    let series = vec![
        (
            "filter pass rate".to_owned(),
            per_method(study, |r| r.pass_rate),
        ),
        (
            "mean D score".to_owned(),
            per_method(study, |r| r.mean_score),
        ),
        (
            "style fidelity".to_owned(),
            per_method(study, |r| r.fidelity),
        ),
    ];
    grouped_bars(
        &path,
        "Samples: discriminator pass rate and score, style fidelity",
        "share",
        &methods,
        &series,
    )?;
    written.push(path);

    if let Some(grid) = study.targets.first().and_then(|t| sample_grid(&t.examples)) {
        let path = dir.join("augmentation_samples.png");
        grid.save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}
