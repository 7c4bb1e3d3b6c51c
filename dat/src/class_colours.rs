//! How well a painting fits a robot's style, judged against the colours each
//! class takes in the robot's own real frames (issue "PARL's effect", "a
//! filter that filters").
//!
//! Why not D_j's score, as the paper filters: measured in docs/quality.md
//! ("The quality filter"), D_j ranks G_j's good paintings below every
//! degraded set but noise, so no threshold on it keeps good paintings and
//! rejects bad ones. What a good painting of map m in robot j's style must
//! do is what this model checks directly: each pixel of class c looks like
//! class c does in j's frames. So a painting in another robot's colours, one
//! under noise, or one whose pixels do not follow its map falls out.
//!
//! The model is one Gaussian per class over RGB ([−1, 1] units): a mean and
//! a covariance, 3 + 6 numbers a class, aggregate statistics of the robot's
//! frames that it may share as it shares its dataset statistics. A pixel is
//! *in style* when its squared Mahalanobis distance under its class's
//! Gaussian is at most [`IN_STYLE_CHI2`]; a painting's score is the share of
//! its pixels in style, counting only classes the robot has seen. Real
//! frames score about 0.99 and G_j's paintings 0.4–0.6, so the threshold is
//! calibrated on the robot's own paintings of its validation maps (their
//! 15 % quantile, chosen on a development run: docs/quality.md).

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// χ² with 3 degrees of freedom at 0.99: a pixel drawn from its class's
/// Gaussian lies within it 99 % of the time.
pub const IN_STYLE_CHI2: f64 = 11.345;

/// Added to each covariance's diagonal ([−1, 1]² units, σ ≈ 0.03, about
/// 4/255): a class of one flat colour would otherwise reject any painting
/// that is a shade off.
pub const COVARIANCE_FLOOR: f64 = 1e-3;

/// A class is judged only where the robot's frames showed it on at least
/// this many pixels.
pub const MIN_CLASS_PIXELS: u64 = 64;

/// One class's colour Gaussian.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassColour {
    /// The class id (`parl_sim::classes`).
    pub class: u8,
    /// Pixels it was fitted on.
    pub pixels: u64,
    /// Mean RGB in [−1, 1].
    pub mean: [f64; 3],
    /// Covariance, row-major 3×3, floor included.
    pub covariance: [f64; 9],
}

/// Per-class colour Gaussians of one robot's real frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassColours {
    /// The classes seen on at least [`MIN_CLASS_PIXELS`] pixels.
    pub classes: Vec<ClassColour>,
}

/// Running sums for one class.
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    n: u64,
    x: [f64; 3],
    xx: [f64; 9],
}

/// The running sums [`ClassColours::fit`] takes frame by frame.
#[derive(Debug, Clone)]
struct ClassColourFit {
    sums: Vec<Sums>,
}

impl Default for ClassColourFit {
    fn default() -> Self {
        Self {
            sums: vec![Sums::default(); 256],
        }
    }
}

/// Checks that a planar (3, h, w) image and a map of h·w classes agree.
fn check_sizes(rgb: &[f32], classes: &[u8]) -> Result<()> {
    if rgb.len() != 3 * classes.len() {
        return Err(Error::Input(format!(
            "class colours: image of {} values for a map of {} pixels (want 3 per pixel)",
            rgb.len(),
            classes.len()
        )));
    }
    Ok(())
}

impl ClassColourFit {
    /// Adds one real frame: `rgb` planar (3, h, w) in [−1, 1], `classes` its
    /// map (255 = ignore).
    fn add(&mut self, rgb: &[f32], classes: &[u8]) -> Result<()> {
        check_sizes(rgb, classes)?;
        let plane = classes.len();
        for (i, &c) in classes.iter().enumerate() {
            if c == 255 {
                continue;
            }
            let px = [rgb[i], rgb[plane + i], rgb[2 * plane + i]].map(f64::from);
            let s = &mut self.sums[usize::from(c)];
            s.n += 1;
            for a in 0..3 {
                s.x[a] += px[a];
                for b in 0..3 {
                    s.xx[3 * a + b] += px[a] * px[b];
                }
            }
        }
        Ok(())
    }

    /// The Gaussians of every class seen often enough.
    fn finish(&self) -> ClassColours {
        let classes = self
            .sums
            .iter()
            .enumerate()
            .filter(|(_, s)| s.n >= MIN_CLASS_PIXELS)
            .map(|(c, s)| {
                let n = s.n as f64;
                let mean = s.x.map(|v| v / n);
                let mut covariance = [0.0; 9];
                for a in 0..3 {
                    for b in 0..3 {
                        covariance[3 * a + b] = s.xx[3 * a + b] / n - mean[a] * mean[b];
                    }
                    covariance[4 * a] += COVARIANCE_FLOOR;
                }
                ClassColour {
                    class: c as u8,
                    pixels: s.n,
                    mean,
                    covariance,
                }
            })
            .collect();
        ClassColours { classes }
    }
}

/// The inverse of a symmetric positive-definite 3×3 matrix (row-major), or
/// `None` if it is singular.
fn invert3(m: &[f64; 9]) -> Option<[f64; 9]> {
    let cof = [
        m[4] * m[8] - m[5] * m[7],
        m[2] * m[7] - m[1] * m[8],
        m[1] * m[5] - m[2] * m[4],
        m[5] * m[6] - m[3] * m[8],
        m[0] * m[8] - m[2] * m[6],
        m[2] * m[3] - m[0] * m[5],
        m[3] * m[7] - m[4] * m[6],
        m[1] * m[6] - m[0] * m[7],
        m[0] * m[4] - m[1] * m[3],
    ];
    let det = det3(m);
    (det.abs() > f64::EPSILON).then(|| cof.map(|v| v / det))
}

/// The determinant of a row-major 3×3 matrix.
fn det3(m: &[f64; 9]) -> f64 {
    m[0] * (m[4] * m[8] - m[5] * m[7])
        + m[1] * (m[5] * m[6] - m[3] * m[8])
        + m[2] * (m[3] * m[7] - m[4] * m[6])
}

impl ClassColours {
    /// Fits the Gaussians to real frames, each a planar (3, h, w) image in
    /// [−1, 1] and its map.
    /// Frames are taken one at a time, so they may be converted as they come.
    pub fn fit<I, R, C>(frames: I) -> Result<Self>
    where
        I: IntoIterator<Item = (R, C)>,
        R: AsRef<[f32]>,
        C: AsRef<[u8]>,
    {
        let mut fit = ClassColourFit::default();
        for (rgb, classes) in frames {
            fit.add(rgb.as_ref(), classes.as_ref())?;
        }
        Ok(fit.finish())
    }

    /// The share of `rgb`'s pixels in style for their class in `classes`
    /// (planar (3, h, w) in [−1, 1]); pixels of a class the model lacks do
    /// not count. A map with no judged pixel scores 0: nothing shows that
    /// the painting is in style.
    pub fn score(&self, rgb: &[f32], classes: &[u8]) -> Result<f32> {
        let counts = self.class_counts(rgb, classes)?;
        let (judged, in_style) = counts
            .iter()
            .fold((0, 0), |(j, i), c| (j + c.judged, i + c.in_style));
        Ok(share(in_style, judged))
    }

    /// Judged and in-style pixels of each class the model has that the map
    /// shows.
    pub fn class_counts(&self, rgb: &[f32], classes: &[u8]) -> Result<Vec<ClassCount>> {
        check_sizes(rgb, classes)?;
        let mut inverse: Vec<Option<([f64; 3], [f64; 9])>> = vec![None; 256];
        for c in &self.classes {
            let inv = invert3(&c.covariance).ok_or_else(|| {
                Error::Config(format!(
                    "class colours: class {} has a singular covariance",
                    c.class
                ))
            })?;
            inverse[usize::from(c.class)] = Some((c.mean, inv));
        }
        let plane = classes.len();
        let mut counts = vec![(0u64, 0u64); 256];
        for (i, &c) in classes.iter().enumerate() {
            let Some((mean, inv)) = &inverse[usize::from(c)] else {
                continue;
            };
            let px = [rgb[i], rgb[plane + i], rgb[2 * plane + i]].map(f64::from);
            let d = [px[0] - mean[0], px[1] - mean[1], px[2] - mean[2]];
            let mut m2 = 0.0;
            for a in 0..3 {
                for b in 0..3 {
                    m2 += d[a] * inv[3 * a + b] * d[b];
                }
            }
            let count = &mut counts[usize::from(c)];
            count.0 += 1;
            count.1 += u64::from(m2 <= IN_STYLE_CHI2);
        }
        Ok(counts
            .into_iter()
            .enumerate()
            .filter(|(_, (judged, _))| *judged > 0)
            .map(|(class, (judged, in_style))| ClassCount {
                class: class as u8,
                judged,
                in_style,
            })
            .collect())
    }
}

/// The quantile of the robot's own paintings of its validation maps that its
/// threshold sits at: the smallest of 5, 10, 15 and 20 % that rejected ≥ 90 %
/// of every degraded set on the development run (docs/quality.md).
pub const CALIBRATION_QUANTILE: f32 = 0.15;

/// The `q` quantile of `scores` (nearest rank), `None` for no scores.
pub fn quantile(scores: &[f32], q: f32) -> Option<f32> {
    let mut s: Vec<f32> = scores.iter().copied().filter(|v| v.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f32::total_cmp);
    let i = ((s.len() as f32 - 1.) * q.clamp(0., 1.)).round() as usize;
    Some(s[i.min(s.len() - 1)])
}

/// A robot's quality filter, as it uploads it with its dataset statistics: its
/// class colours and the score a painting in its style must reach.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StyleFilter {
    /// The colours of the robot's real training frames.
    pub colours: ClassColours,
    /// A painting passes when its score is at least this.
    pub threshold: f32,
    /// The quantile of the calibration paintings' scores `threshold` is.
    pub quantile: f32,
    /// Paintings of the robot's validation maps it was calibrated on.
    pub calibration_paintings: usize,
}

impl StyleFilter {
    /// The filter whose threshold is the `q` quantile of `painting_scores`,
    /// the scores of the robot's own paintings of its validation maps.
    pub fn calibrate(colours: ClassColours, painting_scores: &[f32], q: f32) -> Result<Self> {
        let threshold = quantile(painting_scores, q).ok_or_else(|| {
            Error::Input("style filter: no painting to calibrate the threshold on".into())
        })?;
        Ok(Self {
            colours,
            threshold,
            quantile: q,
            calibration_paintings: painting_scores.len(),
        })
    }

    /// Whether a painting with this score passes.
    pub fn keeps(&self, score: f32) -> bool {
        score >= self.threshold
    }

    /// Checks a filter that came from elsewhere (a robot's upload): finite
    /// numbers, a threshold and quantile in [0, 1], each class once, and
    /// covariances that are symmetric with a positive determinant.
    pub fn check(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Input(format!("style filter: {what}")));
        for (name, v) in [("threshold", self.threshold), ("quantile", self.quantile)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{name} {v} is not in [0, 1]"));
            }
        }
        if self.colours.classes.is_empty() {
            return bad("no class colours".into());
        }
        let mut seen = [false; 256];
        for c in &self.colours.classes {
            if std::mem::replace(&mut seen[usize::from(c.class)], true) {
                return bad(format!("class {} appears twice", c.class));
            }
            let m = &c.covariance;
            if c.mean.iter().chain(m).any(|v| !v.is_finite()) {
                return bad(format!(
                    "class {} has a non-finite mean or covariance",
                    c.class
                ));
            }
            let symmetric = [(1, 3), (2, 6), (5, 7)]
                .iter()
                .all(|&(a, b)| (m[a] - m[b]).abs() <= 1e-9 * (1. + m[a].abs()));
            if !symmetric || m[0] <= 0. || m[4] <= 0. || m[8] <= 0. || det3(m) <= f64::EPSILON {
                return bad(format!(
                    "class {}'s covariance is not symmetric positive definite",
                    c.class
                ));
            }
        }
        Ok(())
    }
}

/// One class's pixels in a scored painting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClassCount {
    /// The class id.
    pub class: u8,
    /// Its pixels in the map (of a class the model has).
    pub judged: u64,
    /// Those whose colour is in style.
    pub in_style: u64,
}

/// `part / whole`, 0 for an empty whole.
pub fn share(part: u64, whole: u64) -> f32 {
    if whole == 0 {
        0.0
    } else {
        (part as f64 / whole as f64) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4×8 image: class 0 (top half) around `a`, class 1 (bottom) around
    /// `b`, with a small deterministic wobble; returns (planar rgb, map).
    fn two_class_frame(a: [f32; 3], b: [f32; 3], wobble: f32) -> (Vec<f32>, Vec<u8>) {
        let (h, w) = (4, 8);
        let classes: Vec<u8> = (0..h * w).map(|i| u8::from(i >= h * w / 2)).collect();
        let mut rgb = vec![0.0; 3 * h * w];
        for (i, &c) in classes.iter().enumerate() {
            let base = if c == 0 { a } else { b };
            for k in 0..3 {
                let jitter = wobble * (((i * 7 + k * 3) % 5) as f32 - 2.0) / 2.0;
                rgb[k * h * w + i] = base[k] + jitter;
            }
        }
        (rgb, classes)
    }

    fn model() -> ClassColours {
        let frames: Vec<_> = (0..8)
            .map(|_| two_class_frame([0.5, 0.1, -0.3], [-0.4, -0.4, -0.2], 0.05))
            .collect();
        ClassColours::fit(frames.iter().map(|(r, c)| (r.as_slice(), c.as_slice())))
            .expect("valid sizes")
    }

    #[test]
    fn a_frame_in_the_robots_colours_is_in_style() {
        let (rgb, classes) = two_class_frame([0.5, 0.1, -0.3], [-0.4, -0.4, -0.2], 0.05);
        assert_eq!(model().score(&rgb, &classes).expect("valid sizes"), 1.0);
    }

    #[test]
    fn another_robots_colours_and_a_swapped_map_are_not() {
        let m = model();
        let (other, classes) = two_class_frame([-0.2, 0.6, 0.6], [0.3, 0.3, 0.3], 0.05);
        assert_eq!(m.score(&other, &classes).expect("valid sizes"), 0.0);
        // The right colours under the wrong classes: the map is not followed.
        let (rgb, mut swapped) = two_class_frame([0.5, 0.1, -0.3], [-0.4, -0.4, -0.2], 0.05);
        swapped.iter_mut().for_each(|c| *c = 1 - *c);
        assert_eq!(m.score(&rgb, &swapped).expect("valid sizes"), 0.0);
    }

    #[test]
    fn noise_lowers_the_score() {
        let (rgb, classes) = two_class_frame([0.5, 0.1, -0.3], [-0.4, -0.4, -0.2], 0.6);
        let s = model().score(&rgb, &classes).expect("valid sizes");
        assert!(s < 0.5, "noisy frame scored {s}");
    }

    #[test]
    fn unseen_classes_are_not_judged_and_sizes_must_agree() {
        let m = model();
        let (rgb, _) = two_class_frame([0.5, 0.1, -0.3], [-0.4, -0.4, -0.2], 0.05);
        assert_eq!(
            m.score(&rgb, &vec![7u8; rgb.len() / 3])
                .expect("valid sizes"),
            0.0
        );
        assert!(
            m.score(&rgb[..rgb.len() - 1], &vec![0u8; rgb.len() / 3])
                .is_err()
        );
        assert_eq!(m.classes.len(), 2);
        assert_eq!(m.classes[0].pixels, 8 * 16);
    }

    #[test]
    fn a_calibrated_filter_keeps_what_scores_at_least_its_quantile() {
        let scores: Vec<f32> = (0..=100).map(|i| i as f32 / 100.).collect();
        let filter = StyleFilter::calibrate(model(), &scores, CALIBRATION_QUANTILE)
            .expect("finite scores calibrate");
        assert_eq!(filter.threshold, 0.15);
        assert_eq!(filter.calibration_paintings, 101);
        let kept = scores.iter().filter(|&&s| filter.keeps(s)).count();
        assert_eq!(kept, 86);
        assert!(filter.check().is_ok());
        assert!(StyleFilter::calibrate(model(), &[], 0.15).is_err());
        assert!(StyleFilter::calibrate(model(), &[f32::NAN], 0.15).is_err());
    }

    #[test]
    fn an_uploaded_filter_is_checked_before_use() {
        let good = StyleFilter::calibrate(model(), &[0.5], 0.15).expect("one score calibrates");
        let broken = |f: &dyn Fn(&mut StyleFilter)| {
            let mut filter = good.clone();
            f(&mut filter);
            filter.check().expect_err("a broken filter").to_string()
        };
        assert!(broken(&|f| f.threshold = 1.5).contains("threshold"));
        assert!(broken(&|f| f.colours.classes.clear()).contains("no class"));
        assert!(
            broken(&|f| {
                let c = f.colours.classes[0].clone();
                f.colours.classes.push(c)
            })
            .contains("twice")
        );
        assert!(broken(&|f| f.colours.classes[0].mean[1] = f64::NAN).contains("non-finite"));
        assert!(broken(&|f| f.colours.classes[0].covariance = [0.0; 9]).contains("definite"));
        assert!(broken(&|f| f.colours.classes[0].covariance[1] = 0.5).contains("definite"));
    }
}
