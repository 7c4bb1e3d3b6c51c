//! The segmenter of the DAT Network's first stage (paper Fig. 4: "a single image of the
//! scenario is input into panoptic to obtain an instance map and a semantic map"): a small
//! U-Net from a frame to per-pixel class logits, trained with cross-entropy (255 ignored);
//! instances are the 4-connected regions of thing classes. Used by a robot whose frames have
//! no maps.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::Deserialize;

use crate::checkpoint::{TensorSpecs, specs_of};
use crate::encoding::IGNORE;
use crate::init::seeded_var_builder;
use crate::nn::{Activation, ConvNormAct, ConvSpec, IN_EPS};
use crate::ops::{self, Conv2d, ConvParams, ConvTranspose2d};

/// He initialisation: the segmenter is a plain classifier, not a Pix2PixHD network.
const KAIMING: candle_nn::Init = candle_nn::init::DEFAULT_KAIMING_NORMAL;

/// Segmenter geometry.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegmenterConfig {
    pub num_classes: usize,
    /// Channels of the first level; each of the `depth` down-samplings doubles them.
    pub nf: usize,
    pub depth: usize,
    /// Classes whose connected regions are instances (Cityscapes train ids 11–18: person,
    /// rider, car, truck, bus, train, motorcycle, bicycle).
    pub thing_classes: Vec<u8>,
}

impl SegmenterConfig {
    pub fn tiny() -> Self {
        Self {
            num_classes: 20,
            nf: 8,
            depth: 2,
            thing_classes: (11..=18).collect(),
        }
    }

    pub fn two_core() -> Self {
        Self {
            nf: 16,
            depth: 3,
            ..Self::tiny()
        }
    }

    pub fn paper() -> Self {
        Self {
            nf: 64,
            depth: 4,
            ..Self::tiny()
        }
    }
}

impl Default for SegmenterConfig {
    fn default() -> Self {
        Self::two_core()
    }
}

#[derive(Debug, Clone)]
struct UpBlock {
    up: ConvTranspose2d,
    fuse: ConvNormAct,
}

/// Keys `stem.*`, `down.{i}.*`, `up.{i}.{up,fuse}.*`, `out.*`.
#[derive(Debug, Clone)]
pub struct Segmenter {
    stem: ConvNormAct,
    downs: Vec<ConvNormAct>,
    ups: Vec<UpBlock>,
    out: Conv2d,
}

impl Segmenter {
    pub fn new(cfg: &SegmenterConfig, vb: VarBuilder) -> Result<Self> {
        let spec = |c_in, c_out, kernel, stride, padding| ConvSpec {
            c_in,
            c_out,
            kernel,
            stride,
            padding,
            reflect: 0,
        };
        let relu = Activation::Relu;
        let stem = ConvNormAct::new(spec(3, cfg.nf, 3, 1, 1), true, relu, KAIMING, vb.pp("stem"))?;
        let downs = (0..cfg.depth)
            .map(|i| {
                let c = cfg.nf << i;
                ConvNormAct::new(
                    spec(c, 2 * c, 4, 2, 1),
                    true,
                    relu,
                    KAIMING,
                    vb.pp(format!("down.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        let ups = (0..cfg.depth)
            .map(|i| {
                let c = cfg.nf << (cfg.depth - i);
                let vb = vb.pp(format!("up.{i}"));
                Ok(UpBlock {
                    up: ConvTranspose2d::new(
                        c,
                        c / 2,
                        4,
                        ConvParams::new(2, 1),
                        true,
                        KAIMING,
                        vb.pp("up"),
                    )?,
                    fuse: ConvNormAct::new(
                        spec(c, c / 2, 3, 1, 1),
                        true,
                        relu,
                        KAIMING,
                        vb.pp("fuse"),
                    )?,
                })
            })
            .collect::<Result<_>>()?;
        let out = Conv2d::new(
            cfg.nf,
            cfg.num_classes,
            1,
            ConvParams::new(1, 0),
            true,
            KAIMING,
            vb.pp("out"),
        )?;
        Ok(Self {
            stem,
            downs,
            ups,
            out,
        })
    }

    pub fn tensor_specs(cfg: &SegmenterConfig) -> Result<TensorSpecs> {
        let map = VarMap::new();
        Self::new(cfg, seeded_var_builder(&map, 0, &Device::Cpu))?;
        Ok(specs_of(&map))
    }

    /// Class ids (b·h·w, row-major per frame) of the most likely class per pixel.
    pub fn predict(&self, frames: &Tensor) -> Result<Vec<Vec<u8>>> {
        let labels = self.forward(frames)?.argmax(1)?.to_dtype(DType::U32)?;
        let (b, h, w) = labels.dims3()?;
        let flat = labels.reshape((b, h * w))?.to_vec2::<u32>()?;
        Ok(flat
            .into_iter()
            .map(|r| r.into_iter().map(|c| c as u8).collect())
            .collect())
    }
}

impl Module for Segmenter {
    /// (b, 3, h, w) → logits (b, num_classes, h, w); h, w divisible by 2^depth.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut skips = vec![self.stem.forward(xs)?];
        for d in &self.downs {
            let next = d.forward(skips.last().unwrap_or(xs))?;
            skips.push(next);
        }
        let mut xs = skips.pop().unwrap_or_else(|| xs.clone());
        for u in &self.ups {
            let up = ops::instance_norm_act(&u.up.forward(&xs)?, IN_EPS, None)?;
            let skip = skips.pop().unwrap_or_else(|| up.clone());
            xs = u.fuse.forward(&Tensor::cat(&[&up, &skip], 1)?)?;
        }
        self.out.forward(&xs)
    }
}

/// Mean cross-entropy over pixels whose label is not 255. `labels`: (b, h, w) u32.
pub fn cross_entropy_ignoring(logits: &Tensor, labels: &Tensor) -> Result<Tensor> {
    let ignore = labels.ones_like()?.affine(IGNORE as f64, 0.)?;
    let valid = labels.ne(&ignore)?;
    let safe = valid.where_cond(labels, &labels.zeros_like()?)?;
    let logp = candle_nn::ops::log_softmax(logits, 1)?;
    let picked = logp
        .gather(&safe.unsqueeze(1)?.contiguous()?, 1)?
        .squeeze(1)?;
    let mask = valid.to_dtype(DType::F32)?;
    let n = mask.sum_all()?.clamp(1., f64::MAX)?;
    (picked * &mask)?.sum_all()?.neg()?.div(&n)
}

/// 4-connected regions of `thing_classes`, numbered `class * 1000 + k` (k from 0 per class,
/// Cityscapes' encoding with the map's own class ids); every other pixel gets its class id.
pub fn connected_instances(
    labels: &[u8],
    height: usize,
    width: usize,
    thing_classes: &[u8],
) -> Vec<u32> {
    let mut ids: Vec<u32> = labels.iter().map(|&c| c as u32).collect();
    let mut seen = vec![false; labels.len()];
    let mut next = [0u32; 256];
    for start in 0..labels.len().min(height * width) {
        let c = labels[start];
        if seen[start] || !thing_classes.contains(&c) {
            continue;
        }
        let id = c as u32 * 1000 + next[c as usize];
        next[c as usize] += 1;
        let mut stack = vec![start];
        seen[start] = true;
        while let Some(p) = stack.pop() {
            ids[p] = id;
            let (y, x) = (p / width, p % width);
            let mut visit = |q: usize| {
                if !seen[q] && labels[q] == c {
                    seen[q] = true;
                    stack.push(q);
                }
            };
            if y > 0 {
                visit(p - width);
            }
            if y + 1 < height {
                visit(p + width);
            }
            if x > 0 {
                visit(p - 1);
            }
            if x + 1 < width {
                visit(p + 1);
            }
        }
    }
    ids
}

/// Mean intersection-over-union over the classes present in `pred` or `target` (pixels
/// labelled 255 in `target` are skipped).
pub fn mean_iou(pred: &[u8], target: &[u8], num_classes: usize) -> f32 {
    let mut inter = vec![0u64; num_classes];
    let mut union = vec![0u64; num_classes];
    for (&p, &t) in pred.iter().zip(target) {
        if t == IGNORE {
            continue;
        }
        let (p, t) = (p as usize, t as usize);
        if p == t && p < num_classes {
            inter[p] += 1;
            union[p] += 1;
        } else {
            if p < num_classes {
                union[p] += 1;
            }
            if t < num_classes {
                union[t] += 1;
            }
        }
    }
    let ious: Vec<f32> = inter
        .iter()
        .zip(&union)
        .filter(|(_, u)| **u > 0)
        .map(|(i, u)| *i as f32 / *u as f32)
        .collect();
    if ious.is_empty() {
        0.
    } else {
        ious.iter().sum::<f32>() / ious.len() as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::load_varmap;
    use crate::optim::AdamConfig;
    use crate::testing::{assert_every_parameter_gets_a_gradient, rand_tensor};
    use crate::train::segmenter::{SEGMENTER_FILE, SegmenterTrainer};
    use crate::train::{LoopConfig, TensorSource, run_epochs};

    /// Frames whose colour encodes the class: sky (10) above, road (0) below, a car (13) box.
    fn data(n: usize) -> (Tensor, Tensor, Vec<Vec<u8>>) {
        let (h, w) = (16, 32);
        let mut frames = Vec::new();
        let mut labels = Vec::new();
        for s in 0..n {
            let lab: Vec<u8> = (0..h * w)
                .map(|i| {
                    let (y, x) = (i / w, i % w);
                    let cx = 4 + 5 * s % 20;
                    if (9..13).contains(&y) && (cx..cx + 6).contains(&x) {
                        13
                    } else if y < 6 + s % 3 {
                        10
                    } else if y == 7 && x == 0 {
                        IGNORE
                    } else {
                        0
                    }
                })
                .collect();
            let colour = |c: u8| match c {
                10 => [-0.2f32, 0.4, 0.9],
                13 => [0.9, -0.7, -0.7],
                _ => [-0.4, -0.4, -0.4],
            };
            let mut v = vec![0f32; 3 * h * w];
            for (i, &c) in lab.iter().enumerate() {
                for ch in 0..3 {
                    v[ch * h * w + i] = colour(c)[ch];
                }
            }
            frames.push(Tensor::from_vec(v, (3, h, w), &Device::Cpu).expect("t"));
            labels.push(lab);
        }
        let frames = (Tensor::stack(&frames, 0).expect("s")
            + rand_tensor(&[n, 3, h, w], 2, -0.1, 0.1))
        .expect("n");
        let flat: Vec<u32> = labels.iter().flatten().map(|&c| c as u32).collect();
        let lt = Tensor::from_vec(flat, (n, h, w), &Device::Cpu).expect("l");
        (frames, lt, labels)
    }

    #[test]
    fn learns_a_tiny_set_with_gradients_everywhere_and_reloads() -> anyhow::Result<()> {
        let cfg = SegmenterConfig::tiny();
        let mut t =
            SegmenterTrainer::new(&cfg, AdamConfig::default().with_lr(1e-2), 0, &Device::Cpu)?;
        let (frames, labels, maps) = data(4);
        let logits = t.net().forward(&frames)?;
        assert_eq!(logits.dims(), &[4, 20, 16, 32]);
        let loss = cross_entropy_ignoring(&logits, &labels)?;
        assert_every_parameter_gets_a_gradient(t.vars(), &loss, "segmenter");
        let src = TensorSource::new(vec![frames.clone(), labels])?;
        let lc = LoopConfig {
            epochs: 25,
            batch_size: 4,
            seed: 0,
            progress: false,
        };
        let dir = tempfile::tempdir()?;
        let hist = run_epochs(&mut t, &src, &lc, Some(dir.path()))?;
        let (a, b) = (
            hist[0].values["cross_entropy"],
            hist[24].values["cross_entropy"],
        );
        assert!(b < 0.3 * a, "{a} -> {b}");
        let pred = t.net().predict(&frames)?;
        let miou = mean_iou(&pred[0], &maps[0], 20);
        assert!(miou > 0.8, "mIoU {miou}");
        let fresh = SegmenterTrainer::new(&cfg, AdamConfig::default(), 9, &Device::Cpu)?;
        load_varmap(fresh.vars(), &dir.path().join(SEGMENTER_FILE))?;
        assert_eq!(fresh.net().predict(&frames)?, pred);
        Ok(())
    }

    #[test]
    fn cross_entropy_skips_ignored_pixels() -> anyhow::Result<()> {
        let logits = Tensor::new(&[[[[0f32, 5.]], [[0., 0.]]]], &Device::Cpu)?; // (1, 2, 1, 2)
        let labels = Tensor::new(&[[[0u32, 255]]], &Device::Cpu)?;
        let l = cross_entropy_ignoring(&logits, &labels)?.to_scalar::<f32>()?;
        assert!((l - 2f32.ln()).abs() < 1e-5, "{l}");
        Ok(())
    }

    #[test]
    fn instances_are_connected_thing_regions_and_miou_counts_classes() {
        #[rustfmt::skip]
        let labels = [
            13, 13, 0, 13,
            0,  0,  0, 13,
            11, 0,  0, 0,
        ];
        let ids = connected_instances(&labels, 3, 4, &[11, 13]);
        assert_eq!(
            ids,
            vec![13000, 13000, 0, 13001, 0, 0, 0, 13001, 11000, 0, 0, 0]
        );
        assert_eq!(mean_iou(&labels, &labels, 20), 1.);
        let mut wrong = labels;
        wrong[0] = 0;
        let m = mean_iou(&wrong, &labels, 20);
        assert!(m < 1. && m > 0.5);
    }
}
