//! Data augmentations with one interface, so that the experiments of Table I/III compare them
//! on equal terms: the two photometric/geometric baselines here (colour jitter, random resized
//! crop, as torchvision defines them) and the DAT augmentation (instance insertion + style
//! re-painting + discriminator filter, [`crate::dat::DatAugmentation`]).
//!
//! A steering label belongs to the scene; an augmentation returns new frames of the scene and
//! the caller keeps (or, for DAT, obtains from the labelling farm) their labels.

use candle_core::{Device, Tensor};
use rand::{Rng, RngCore};
use serde::Deserialize;

use crate::error::{Error, Result};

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
}
