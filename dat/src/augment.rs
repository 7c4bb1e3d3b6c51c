//! Data augmentations with one interface, so that the experiments of Table I/III compare them
//! on equal terms: the two photometric/geometric baselines here (colour jitter, random resized
//! crop, as torchvision defines them) and the DAT augmentation (instance insertion + style
//! re-painting + discriminator filter, [`DatAugmentation`]).
//!
//! A steering label belongs to the scene; an augmentation returns new frames of the scene and
//! the caller keeps (or, for DAT, obtains from the labelling farm) their labels.

use candle_core::{Device, Tensor};
use rand::{Rng, RngCore};
use serde::Deserialize;

use crate::discriminator::MultiscaleDiscriminator;
use crate::encoding::generator_input;
use crate::error::{Error, Result};
use crate::generator::Generator;
use crate::where_what::WhereWhat;

/// What an augmentation may look at: the frame, and its maps where the robot has them.
#[derive(Debug, Clone)]
pub struct Scene {
    /// (3, h, w) in [−1, 1].
    pub frame: Tensor,
    /// Row-major class ids (h·w).
    pub semantic: Vec<u8>,
    /// Row-major instance ids (h·w).
    pub instances: Vec<u32>,
}

/// One augmented sample.
#[derive(Debug, Clone)]
pub struct Augmented {
    /// (3, h, w) in [−1, 1].
    pub frame: Tensor,
    /// The augmented maps when the augmentation changes the scene's layout (DAT), else `None`.
    pub semantic: Option<Vec<u8>>,
    pub instances: Option<Vec<u32>>,
    /// Index of the style (robot) the frame is painted in, for DAT.
    pub style: Option<usize>,
}

impl Augmented {
    fn frame_only(frame: Tensor) -> Self {
        Self {
            frame,
            semantic: None,
            instances: None,
            style: None,
        }
    }
}

/// A data augmentation: `copies` new samples of `scene` (an augmentation that filters, as DAT
/// does, may return fewer).
pub trait Augmentation {
    fn name(&self) -> &'static str;
    fn augment(
        &self,
        scene: &Scene,
        copies: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<Augmented>>;
}

/// torchvision's `ColorJitter(brightness, contrast, saturation, hue)`: each factor drawn
/// uniformly from [1 − x, 1 + x] (hue: a shift in [−hue, hue] turns, applied as a rotation
/// of the chroma plane in YIQ space), in random order per copy.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ColorJitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
}

impl Default for ColorJitter {
    fn default() -> Self {
        Self {
            brightness: 0.4,
            contrast: 0.4,
            saturation: 0.4,
            hue: 0.1,
        }
    }
}

fn rgb01(frame: &Tensor) -> Result<(Vec<f32>, usize, usize)> {
    let (c, h, w) = frame.dims3()?;
    if c != 3 {
        return Err(Error::Input(format!("frames have 3 channels, got {c}")));
    }
    let v = frame.flatten_all()?.to_vec1::<f32>()?;
    Ok((v.iter().map(|x| (x + 1.) / 2.).collect(), h, w))
}

fn from_rgb01(v: Vec<f32>, h: usize, w: usize, device: &Device) -> Result<Tensor> {
    let v: Vec<f32> = v.into_iter().map(|x| x.clamp(0., 1.) * 2. - 1.).collect();
    Ok(Tensor::from_vec(v, (3, h, w), device)?)
}

impl ColorJitter {
    /// One jittered copy of a (3, h, w) frame.
    pub fn apply(&self, frame: &Tensor, rng: &mut dyn RngCore) -> Result<Tensor> {
        let (mut v, h, w) = rgb01(frame)?;
        let n = h * w;
        let factor = |x: f32, rng: &mut dyn RngCore| {
            if x > 0. {
                rng.random_range((1. - x).max(0.)..1. + x)
            } else {
                1.
            }
        };
        let mut order = [0usize, 1, 2, 3];
        for i in (1..4).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        let gray = |v: &[f32], i: usize| 0.299 * v[i] + 0.587 * v[n + i] + 0.114 * v[2 * n + i];
        for op in order {
            match op {
                0 => {
                    let b = factor(self.brightness, rng);
                    v.iter_mut().for_each(|x| *x *= b);
                }
                1 => {
                    let c = factor(self.contrast, rng);
                    let mean = (0..n).map(|i| gray(&v, i)).sum::<f32>() / n as f32;
                    v.iter_mut().for_each(|x| *x = (*x - mean) * c + mean);
                }
                2 => {
                    let s = factor(self.saturation, rng);
                    for i in 0..n {
                        let g = gray(&v, i);
                        for ch in 0..3 {
                            v[ch * n + i] = (v[ch * n + i] - g) * s + g;
                        }
                    }
                }
                _ => {
                    if self.hue > 0. {
                        let turn = rng.random_range(-self.hue..self.hue);
                        let (sin, cos) = (turn * std::f32::consts::TAU).sin_cos();
                        for i in 0..n {
                            let (r, g, b) = (v[i], v[n + i], v[2 * n + i]);
                            let y = 0.299 * r + 0.587 * g + 0.114 * b;
                            let ci = 0.596 * r - 0.274 * g - 0.322 * b;
                            let cq = 0.211 * r - 0.523 * g + 0.312 * b;
                            let (ci, cq) = (ci * cos - cq * sin, ci * sin + cq * cos);
                            v[i] = y + 0.956 * ci + 0.621 * cq;
                            v[n + i] = y - 0.272 * ci - 0.647 * cq;
                            v[2 * n + i] = y - 1.106 * ci + 1.703 * cq;
                        }
                    }
                }
            }
            v.iter_mut().for_each(|x| *x = x.clamp(0., 1.));
        }
        from_rgb01(v, h, w, frame.device())
    }
}

impl Augmentation for ColorJitter {
    fn name(&self) -> &'static str {
        "colour jitter"
    }

    fn augment(
        &self,
        scene: &Scene,
        copies: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<Augmented>> {
        (0..copies)
            .map(|_| Ok(Augmented::frame_only(self.apply(&scene.frame, rng)?)))
            .collect()
    }
}

/// torchvision's `RandomResizedCrop`: a crop of area fraction in `scale` and aspect ratio
/// (relative to the frame's) in `ratio`, resized back to the frame size bilinearly.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RandomResizedCrop {
    pub scale: (f32, f32),
    pub ratio: (f32, f32),
}

impl Default for RandomResizedCrop {
    /// A driving frame keeps the road: area 50–100 % rather than torchvision's 8–100 %.
    fn default() -> Self {
        Self {
            scale: (0.5, 1.0),
            ratio: (3. / 4., 4. / 3.),
        }
    }
}

impl RandomResizedCrop {
    /// (top, left, height, width) of a crop, torchvision's sampling with 10 tries and the
    /// whole frame as fall-back.
    pub fn sample_crop(
        &self,
        h: usize,
        w: usize,
        rng: &mut dyn RngCore,
    ) -> (usize, usize, usize, usize) {
        let area = (h * w) as f32;
        for _ in 0..10 {
            let target = area * rng.random_range(self.scale.0..=self.scale.1);
            let log_r = rng.random_range(self.ratio.0.ln()..=self.ratio.1.ln());
            let r = log_r.exp() * w as f32 / h as f32;
            let cw = (target * r).sqrt().round() as usize;
            let ch = (target / r).sqrt().round() as usize;
            if cw >= 1 && ch >= 1 && cw <= w && ch <= h {
                let top = rng.random_range(0..=h - ch);
                let left = rng.random_range(0..=w - cw);
                return (top, left, ch, cw);
            }
        }
        (0, 0, h, w)
    }

    pub fn apply(&self, frame: &Tensor, rng: &mut dyn RngCore) -> Result<Tensor> {
        let (c, h, w) = frame.dims3()?;
        let (top, left, ch, cw) = self.sample_crop(h, w, rng);
        let v = frame.flatten_all()?.to_vec1::<f32>()?;
        let mut out = vec![0f32; c * h * w];
        for y in 0..h {
            let sy = ((y as f32 + 0.5) * ch as f32 / h as f32 - 0.5).clamp(0., (ch - 1) as f32);
            let (y0, fy) = (sy.floor() as usize, sy - sy.floor());
            let y1 = (y0 + 1).min(ch - 1);
            for x in 0..w {
                let sx = ((x as f32 + 0.5) * cw as f32 / w as f32 - 0.5).clamp(0., (cw - 1) as f32);
                let (x0, fx) = (sx.floor() as usize, sx - sx.floor());
                let x1 = (x0 + 1).min(cw - 1);
                for k in 0..c {
                    let at = |yy: usize, xx: usize| v[k * h * w + (top + yy) * w + left + xx];
                    out[k * h * w + y * w + x] = (1. - fy)
                        * ((1. - fx) * at(y0, x0) + fx * at(y0, x1))
                        + fy * ((1. - fx) * at(y1, x0) + fx * at(y1, x1));
                }
            }
        }
        Ok(Tensor::from_vec(out, (c, h, w), frame.device())?)
    }
}

impl Augmentation for RandomResizedCrop {
    fn name(&self) -> &'static str {
        "random resized crop"
    }

    fn augment(
        &self,
        scene: &Scene,
        copies: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<Augmented>> {
        (0..copies)
            .map(|_| Ok(Augmented::frame_only(self.apply(&scene.frame, rng)?)))
            .collect()
    }
}

/// One robot's style: its generator G_j = H_j ∘ E and its discriminator D_j (the quality
/// filter for images painted in that style).
#[derive(Debug, Clone)]
pub struct Style {
    pub generator: Generator,
    pub discriminator: MultiscaleDiscriminator,
}

/// The DAT augmentation (paper Fig. 4 and PARL steps 4–6): insert new instances into the map
/// (Where/What), paint the augmented map in every robot's style, keep the images whose
/// style's discriminator scores them at least `threshold`.
#[derive(Debug, Clone)]
pub struct DatAugmentation {
    pub where_what: WhereWhat,
    pub styles: Vec<Style>,
    /// (class, instances per map) to insert, e.g. [(13, 1), (11, 1)].
    pub insert: Vec<(u8, usize)>,
    pub num_classes: usize,
    pub height: usize,
    pub width: usize,
    pub threshold: f32,
}

/// A map painted in one style, with the filter's verdict.
#[derive(Debug, Clone)]
pub struct Painted {
    pub style: usize,
    /// (3, h, w) in [−1, 1].
    pub frame: Tensor,
    pub score: f32,
}

impl DatAugmentation {
    /// Semantic augmentation: the maps with new instances of every class in `insert`.
    pub fn augment_maps(
        &self,
        semantic: &[u8],
        instances: &[u32],
        rng: &mut dyn RngCore,
    ) -> Result<(Vec<u8>, Vec<u32>)> {
        let (mut sem, mut inst) = (semantic.to_vec(), instances.to_vec());
        for &(class, k) in &self.insert {
            let out =
                self.where_what
                    .insert(&sem, &inst, self.height, self.width, class, k, rng)?;
            sem = out.semantic;
            inst = out.instances;
        }
        Ok((sem, inst))
    }

    /// Style augmentation and filter: the map painted by every style, each scored by its own
    /// discriminator (kept or not is the caller's `threshold` decision, see `augment`).
    pub fn paint(
        &self,
        semantic: &[u8],
        instances: &[u32],
        device: &Device,
    ) -> Result<Vec<Painted>> {
        let cond = generator_input(
            semantic,
            instances,
            self.height,
            self.width,
            self.num_classes,
            device,
        )?
        .unsqueeze(0)?;
        self.styles
            .iter()
            .enumerate()
            .map(|(j, s)| {
                let frame = candle_core::Module::forward(&s.generator, &cond)?;
                let score = s
                    .discriminator
                    .score(&cond, &frame)?
                    .get(0)?
                    .to_scalar::<f32>()?;
                Ok(Painted {
                    style: j,
                    frame: frame.squeeze(0)?,
                    score,
                })
            })
            .collect()
    }
}

impl Augmentation for DatAugmentation {
    fn name(&self) -> &'static str {
        "DAT"
    }

    /// `copies` semantic augmentations, each painted in every style; images below the
    /// threshold are dropped, so up to `copies × styles` samples come back.
    fn augment(
        &self,
        scene: &Scene,
        copies: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<Augmented>> {
        let mut out = Vec::new();
        for _ in 0..copies {
            let (sem, inst) = self.augment_maps(&scene.semantic, &scene.instances, rng)?;
            for p in self.paint(&sem, &inst, scene.frame.device())? {
                if p.score >= self.threshold {
                    out.push(Augmented {
                        frame: p.frame,
                        semantic: Some(sem.clone()),
                        instances: Some(inst.clone()),
                        style: Some(p.style),
                    });
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn scene() -> Scene {
        let frame = crate::testing::rand_tensor(&[3, 16, 32], 1, -0.8, 0.8);
        Scene {
            frame,
            semantic: vec![0; 16 * 32],
            instances: vec![0; 16 * 32],
        }
    }

    #[test]
    fn jitter_changes_colours_keeps_shape_and_range_and_is_seeded() -> anyhow::Result<()> {
        let s = scene();
        let aug: &dyn Augmentation = &ColorJitter::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let out = aug.augment(&s, 3, &mut rng)?;
        assert_eq!(out.len(), 3);
        for a in &out {
            assert_eq!(a.frame.dims(), &[3, 16, 32]);
            assert!(a.frame.abs()?.max_all()?.to_scalar::<f32>()? <= 1.);
            let d = (&a.frame - &s.frame)?
                .abs()?
                .mean_all()?
                .to_scalar::<f32>()?;
            assert!(d > 1e-3);
        }
        let again = aug.augment(&s, 3, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0))?;
        assert_eq!(
            again[2].frame.to_vec3::<f32>()?,
            out[2].frame.to_vec3::<f32>()?
        );
        // With every factor 0 it is the identity.
        let id = ColorJitter {
            brightness: 0.,
            contrast: 0.,
            saturation: 0.,
            hue: 0.,
        };
        let same = id.apply(&s.frame, &mut rng)?;
        let d = (same - &s.frame)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-5);
        Ok(())
    }

    #[test]
    fn crop_is_inside_the_frame_and_full_crop_is_identity() -> anyhow::Result<()> {
        let s = scene();
        let crop = RandomResizedCrop::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let (t, l, h, w) = crop.sample_crop(16, 32, &mut rng);
            assert!(t + h <= 16 && l + w <= 32 && h * w >= 16 * 32 * 4 / 10);
        }
        let full = RandomResizedCrop {
            scale: (1., 1.),
            ratio: (1., 1.),
        };
        let out = full.augment(&s, 1, &mut rng)?;
        let d = (&out[0].frame - &s.frame)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(d < 1e-5);
        Ok(())
    }

    #[test]
    fn dat_paints_every_style_and_filters_by_its_discriminator() -> anyhow::Result<()> {
        use crate::config::Config;
        use crate::init::seeded_var_builder;
        use candle_nn::VarMap;
        let cfg = Config::tiny();
        let dev = Device::Cpu;
        let style = |seed| -> anyhow::Result<Style> {
            let (e, h, d) = (VarMap::new(), VarMap::new(), VarMap::new());
            Ok(Style {
                generator: Generator::new(
                    &cfg.generator,
                    seeded_var_builder(&e, 0, &dev),
                    seeded_var_builder(&h, seed, &dev),
                )?,
                discriminator: MultiscaleDiscriminator::new(
                    &cfg.discriminator,
                    seeded_var_builder(&d, seed, &dev),
                )?,
            })
        };
        let ww = WhereWhat::new(&cfg.where_what, seeded_var_builder(&VarMap::new(), 3, &dev))?;
        let (h, w) = (16, 32);
        let semantic: Vec<u8> = (0..h * w).map(|i| if i / w < 8 { 10 } else { 0 }).collect();
        let scene = Scene {
            frame: Tensor::zeros((3, h, w), candle_core::DType::F32, &dev)?,
            semantic: semantic.clone(),
            instances: semantic.iter().map(|&c| c as u32).collect(),
        };
        let mut dat = DatAugmentation {
            where_what: ww,
            styles: vec![style(1)?, style(2)?],
            insert: vec![(13, 1)],
            num_classes: 20,
            height: h,
            width: w,
            threshold: f32::NEG_INFINITY,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let all = dat.augment(&scene, 2, &mut rng)?;
        assert_eq!(all.len(), 4);
        assert_eq!(all.iter().filter(|a| a.style == Some(1)).count(), 2);
        let sem = all[0].semantic.as_ref().expect("maps");
        assert!(sem.contains(&13), "a car was inserted");
        assert!(sem.iter().zip(&semantic).all(|(a, b)| a == b || *a == 13));
        // Two styles paint the same map differently.
        let d = (&all[0].frame - &all[1].frame)?
            .abs()?
            .mean_all()?
            .to_scalar::<f32>()?;
        assert!(d > 1e-4);
        dat.threshold = f32::INFINITY;
        assert!(dat.augment(&scene, 1, &mut rng)?.is_empty());
        Ok(())
    }
}
