//! The augmentations compared, each turning the target robot's few inputs
//! into extra samples with a label, an intended style and the score of that
//! style's discriminator:
//!
//! * colour jitter and random resized crop (`parl_dat::augment`), applied to
//!   the robot's frames; the label is the frame's own;
//! * DAT semantic only: the round's augmented map (Where/What-inserted
//!   instances) of an input, as the cloud painted it in the robot's own style;
//!   the label is the round's LABEL_SET label of that map (maps the farm
//!   dropped give no sample);
//! * DAT style only: the input's own map (from its MAP_BUNDLE) painted by
//!   E_final ∘ H_j of every other robot j; the label is the frame's own,
//!   since the scene is unchanged;
//! * DAT both: the two above, plus the augmented maps as the cloud painted
//!   them in the other robots' styles (LABEL_SET labels) — every image DAT
//!   makes of an input.
//!
//! DAT keeps only images that pass the filter (D_j ≥ the round's threshold),
//! as the round does; the baselines have no filter, their pass rate is
//! measured only.

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;
use parl_dat::augment::{ColorJitter, RandomResizedCrop};
use parl_dat::encoding::{image_from_rgb8, image_to_rgb8};
use parl_server::round::steps::Cancel;
use parl_server::round::steps::inputs::MapFrame;
use parl_server::round::steps::paint::paint_style;
use parl_sim::dataset::Sample;
use parl_sim::world::Task;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::judge::{Judge, Judged};
use super::round::RoundArtifacts;

/// One augmentation of the study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Method {
    /// The robot's own frames only: the reference row.
    NoAugmentation,
    /// torchvision's ColorJitter(0.4, 0.4, 0.4, 0.1).
    ColourJitter,
    /// torchvision's RandomResizedCrop, area 50–100 %.
    RandomResizedCrop,
    /// Where/What-inserted instances painted in the robot's own style.
    DatSemantic,
    /// The robot's maps painted in the other robots' styles.
    DatStyle,
    /// Both, and their combination.
    DatBoth,
}

impl Method {
    /// Every method, in table order.
    pub const ALL: [Method; 6] = [
        Method::NoAugmentation,
        Method::ColourJitter,
        Method::RandomResizedCrop,
        Method::DatSemantic,
        Method::DatStyle,
        Method::DatBoth,
    ];

    /// Its name in tables and charts.
    pub fn name(self) -> &'static str {
        match self {
            Method::NoAugmentation => "no augmentation",
            Method::ColourJitter => "colour jitter",
            Method::RandomResizedCrop => "random resized crop",
            Method::DatSemantic => "DAT semantic only",
            Method::DatStyle => "DAT style only",
            Method::DatBoth => "DAT both",
        }
    }

    /// Where the labels of its samples come from.
    pub fn label_source(self) -> &'static str {
        match self {
            Method::NoAugmentation => "the robot's own labels",
            Method::ColourJitter | Method::RandomResizedCrop | Method::DatStyle => {
                "the input frame's own label"
            }
            Method::DatSemantic => "the round's LABEL_SET (kept maps only)",
            Method::DatBoth => "own label (style only); LABEL_SET (with insertions)",
        }
    }

    /// Whether its images must pass the discriminator filter to be trained on.
    pub fn filtered(self) -> bool {
        matches!(
            self,
            Method::DatSemantic | Method::DatStyle | Method::DatBoth
        )
    }
}

/// One input of the target robot: a training frame with its map.
#[derive(Debug, Clone)]
pub struct Input {
    /// The robot's sample (frame, label, task).
    pub sample: Sample,
    /// Its map as the robot uploaded it.
    pub map: MapFrame,
    /// The AUGMENTED_MAP_SET index of the map the round made from it.
    pub augmented: Option<usize>,
}

/// One generated sample.
#[derive(Debug, Clone)]
pub struct Generated {
    /// The image.
    pub rgb: RgbImage,
    /// The robot whose style it is meant to show (study index).
    pub style: usize,
    /// That robot's discriminator's score (clamped to [0, 1]).
    pub score: f32,
    /// Its label; `None` when the labelling farm dropped its map.
    pub label: Option<f32>,
    /// The input's task type.
    pub task: Option<Task>,
    /// Instances its map has that the input's map lacks.
    pub inserted: usize,
    /// Index of the input it was made from.
    pub input: usize,
}

fn image(rgb: Vec<u8>, height: u32, width: u32) -> Result<RgbImage> {
    RgbImage::from_raw(width, height, rgb).context("an image of the wrong size")
}

/// An input's real frame as the baselines' CHW tensor on the CPU.
fn input_frame(input: &Input) -> Result<Tensor> {
    let (w, h) = input.sample.rgb.dimensions();
    Ok(image_from_rgb8(
        input.sample.rgb.as_raw(),
        h as usize,
        w as usize,
        &Device::Cpu,
    )?)
}

/// `copies` colour-jittered copies of every input, scored by D of `target`.
pub fn colour_jitter(
    inputs: &[Input],
    target: usize,
    judge: &Judge,
    copies: usize,
    seed: u64,
) -> Result<Vec<Generated>> {
    let jitter = ColorJitter::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    baseline_copies(inputs, target, judge, copies, |input, frame| {
        let (w, h) = input.sample.rgb.dimensions();
        let rgb = image(image_to_rgb8(&jitter.apply(frame, &mut rng)?)?, h, w)?;
        Ok((
            rgb,
            (input.map.semantic.clone(), input.map.instances.clone()),
        ))
    })
}

/// `copies` random resized crops of every input; the map is cropped with the
/// same box (nearest neighbour) so D judges the image against what it shows.
pub fn random_resized_crop(
    inputs: &[Input],
    target: usize,
    judge: &Judge,
    copies: usize,
    seed: u64,
) -> Result<Vec<Generated>> {
    let crop = RandomResizedCrop::default();
    let mut seeds = ChaCha8Rng::seed_from_u64(seed);
    baseline_copies(inputs, target, judge, copies, |input, frame| {
        let (w, h) = input.sample.rgb.dimensions();
        // `apply` draws its box with `sample_crop` first: the same seed
        // gives the same box for the map.
        let s = seeds.next_u64();
        let cropped = crop.apply(frame, &mut ChaCha8Rng::seed_from_u64(s))?;
        let boxed = crop.sample_crop(h as usize, w as usize, &mut ChaCha8Rng::seed_from_u64(s));
        let map = (
            crop_map(&input.map.semantic, h as usize, w as usize, boxed),
            crop_map(&input.map.instances, h as usize, w as usize, boxed),
        );
        Ok((image(image_to_rgb8(&cropped)?, h, w)?, map))
    })
}

/// The two baselines' common loop: `copies` copies of every input, each
/// made by `make` from the input and its frame tensor (the image and the
/// map it shows), then all scored by D of `target` in one pass.
fn baseline_copies(
    inputs: &[Input],
    target: usize,
    judge: &Judge,
    copies: usize,
    mut make: impl FnMut(&Input, &Tensor) -> Result<(RgbImage, (Vec<u8>, Vec<u32>))>,
) -> Result<Vec<Generated>> {
    let mut out = Vec::new();
    let mut maps = Vec::new();
    for (i, input) in inputs.iter().enumerate() {
        let frame = input_frame(input)?;
        for _ in 0..copies {
            let (rgb, map) = make(input, &frame)?;
            out.push(baseline_sample(rgb, input, i, target));
            maps.push(map);
        }
    }
    score_all(&mut out, &maps, judge)?;
    Ok(out)
}

fn baseline_sample(rgb: RgbImage, input: &Input, i: usize, target: usize) -> Generated {
    Generated {
        rgb,
        style: target,
        score: 0.,
        label: input.sample.torque,
        task: input.sample.task,
        inserted: 0,
        input: i,
    }
}

fn score_all(out: &mut [Generated], maps: &[(Vec<u8>, Vec<u32>)], judge: &Judge) -> Result<()> {
    let judged: Vec<Judged<'_>> = out
        .iter()
        .zip(maps)
        .map(|(g, (semantic, instances))| Judged {
            rgb: g.rgb.as_raw(),
            semantic,
            instances,
        })
        .collect();
    let scores = judge.scores(&judged)?;
    for (g, s) in out.iter_mut().zip(scores) {
        g.score = s;
    }
    Ok(())
}

/// A map cropped to `(top, left, ch, cw)` and resized back to h×w, nearest.
pub fn crop_map<T: Copy>(
    map: &[T],
    h: usize,
    w: usize,
    (top, left, ch, cw): (usize, usize, usize, usize),
) -> Vec<T> {
    let mut out = Vec::with_capacity(h * w);
    for y in 0..h {
        let sy = ((y * ch) / h).min(ch - 1);
        for x in 0..w {
            let sx = ((x * cw) / w).min(cw - 1);
            out.push(map[(top + sy) * w + left + sx]);
        }
    }
    out
}

/// The LABEL_SET label of augmented map `m`, if the farm kept one.
fn kept_label(art: &RoundArtifacts, m: usize) -> Option<f32> {
    art.labels
        .maps
        .iter()
        .find(|l| l.map == m)
        .filter(|l| l.kept)
        .and_then(|l| l.label)
}

/// The cloud's painting of input `i`'s augmented map in `style`, as stored.
fn stored_painting(
    art: &RoundArtifacts,
    input: &Input,
    i: usize,
    style: usize,
) -> Result<Option<Generated>> {
    let Some(m) = input.augmented else {
        return Ok(None);
    };
    let rgb = art
        .painted
        .get(style)
        .and_then(|s| s.get(m))
        .filter(|rgb| !rgb.is_empty())
        .with_context(|| format!("the round painted no image of map {m} in style {style}"))?;
    let score = art
        .scores
        .get(style)
        .and_then(|s| s.get(m))
        .copied()
        .with_context(|| format!("QUALITY_SCORES has no score of map {m} in style {style}"))?;
    let (h, w) = (art.config.image_height, art.config.image_width);
    Ok(Some(Generated {
        rgb: image(rgb.clone(), h, w)?,
        style,
        score,
        label: kept_label(art, m),
        task: input.sample.task,
        inserted: art.sources.get(m).map_or(0, |s| s.inserted.len()),
        input: i,
    }))
}

/// DAT semantic only: each input's augmented map in the target's own style.
pub fn dat_semantic(
    art: &RoundArtifacts,
    inputs: &[Input],
    target: usize,
) -> Result<Vec<Generated>> {
    let mut out = Vec::new();
    for (i, input) in inputs.iter().enumerate() {
        out.extend(stored_painting(art, input, i, target)?);
    }
    Ok(out)
}

/// DAT style only: each input's own map painted by every other robot's
/// generator and scored by its discriminator.
pub fn dat_style(art: &RoundArtifacts, inputs: &[Input], target: usize) -> Result<Vec<Generated>> {
    let maps: Vec<MapFrame> = inputs.iter().map(|i| i.map.clone()).collect();
    let (h, w) = (art.config.image_height, art.config.image_width);
    let mut out = Vec::new();
    for (j, robot) in art.robots.iter().enumerate() {
        if j == target {
            continue;
        }
        let painted = paint_style(
            &art.config,
            &maps,
            &art.encoder,
            &robot.style,
            &Cancel::new(),
        )
        .map_err(|e| anyhow::anyhow!("painting in robot {}'s style: {e}", robot.client_id))?;
        for (i, (rgb, score)) in painted.frames.into_iter().zip(painted.scores).enumerate() {
            out.push(Generated {
                rgb: image(rgb, h, w)?,
                style: j,
                score,
                label: inputs[i].sample.torque,
                task: inputs[i].sample.task,
                inserted: 0,
                input: i,
            });
        }
    }
    Ok(out)
}

/// DAT both: `semantic` and `style` (already made) plus the augmented maps
/// in the other robots' styles as the round painted them.
pub fn dat_both(
    art: &RoundArtifacts,
    inputs: &[Input],
    target: usize,
    semantic: &[Generated],
    style: &[Generated],
) -> Result<Vec<Generated>> {
    let mut out: Vec<Generated> = semantic.iter().chain(style).cloned().collect();
    for (i, input) in inputs.iter().enumerate() {
        for j in (0..art.robots.len()).filter(|&j| j != target) {
            out.extend(stored_painting(art, input, i, j)?);
        }
    }
    Ok(out)
}
