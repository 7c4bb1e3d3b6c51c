//! Mean with its 95 % confidence interval over seeds, as the report's
//! tables print them, and paired differences between two methods on the
//! same seeds.

use serde::Serialize;
use statrs::distribution::{ContinuousCDF, StudentsT};

/// Two-sided confidence level of every interval in the report.
pub const CONFIDENCE: f64 = 0.95;

/// Mean and sample standard deviation (n − 1 in the denominator; 0 for a
/// single value) of the finite values of a column, and the mean's 95 %
/// confidence interval from them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanStd {
    /// Arithmetic mean.
    pub mean: f64,
    /// Sample standard deviation.
    pub std: f64,
    /// Values it was computed from.
    pub n: usize,
}

impl MeanStd {
    /// Over the finite `values`; `None` when there are none (a method that
    /// did not run shows "–", never a made-up number).
    pub fn of(values: impl IntoIterator<Item = f64>) -> Option<Self> {
        let v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        let n = v.len();
        let mean = v.iter().sum::<f64>() / n as f64;
        let std = if n > 1 {
            (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        Some(Self { mean, std, n })
    }

    /// Half-width of the 95 % confidence interval of the mean: Student's t
    /// quantile with n − 1 degrees of freedom times std / √n; `None` for a
    /// single value, where there is no interval.
    pub fn ci_half_width(&self) -> Option<f64> {
        if self.n < 2 {
            return None;
        }
        let df = (self.n - 1) as f64;
        let t = StudentsT::new(0.0, 1.0, df)
            .ok()?
            .inverse_cdf(0.5 + CONFIDENCE / 2.0);
        Some(t * self.std / (self.n as f64).sqrt())
    }

    /// The 95 % confidence interval of the mean, `(low, high)`.
    pub fn ci(&self) -> Option<(f64, f64)> {
        self.ci_half_width().map(|h| (self.mean - h, self.mean + h))
    }

    /// `mean ± half-width of the 95 % CI` scaled by `scale` (100 for
    /// percentages) with `digits` decimals; a single value prints alone.
    pub fn format(&self, scale: f64, digits: usize) -> String {
        match self.ci_half_width() {
            Some(h) => format!("{:.digits$} ± {:.digits$}", self.mean * scale, h * scale),
            None => format!("{:.digits$}", self.mean * scale),
        }
    }
}

/// What a paired difference A − B of a lower-is-better measure says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Verdict {
    /// The whole 95 % CI of A − B is below 0: A beats B.
    Beats,
    /// The whole CI is above 0: A loses to B.
    Loses,
    /// The CI contains 0 (or there is none): no difference shown.
    Unresolved,
}

impl Verdict {
    /// Its word in the report.
    pub fn label(self) -> &'static str {
        match self {
            Verdict::Beats => "beats",
            Verdict::Loses => "loses",
            Verdict::Unresolved => "no difference shown",
        }
    }
}

/// The paired difference A − B over the seeds where both were measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Paired {
    /// Mean and spread of the per-seed differences.
    pub difference: MeanStd,
    /// What its CI says (lower is better).
    pub verdict: Verdict,
}

impl Paired {
    /// A − B over the pairs whose values are both finite (a difference with
    /// a non-finite side is itself non-finite, which [`MeanStd::of`] leaves
    /// out); `None` if none.
    pub fn of(pairs: impl IntoIterator<Item = (f64, f64)>) -> Option<Self> {
        let difference = MeanStd::of(pairs.into_iter().map(|(a, b)| a - b))?;
        let verdict = match difference.ci() {
            Some((_, high)) if high < 0.0 => Verdict::Beats,
            Some((low, _)) if low > 0.0 => Verdict::Loses,
            _ => Verdict::Unresolved,
        };
        Some(Self {
            difference,
            verdict,
        })
    }

    /// `mean [low, high]` scaled and rounded like [`MeanStd::format`].
    pub fn format(&self, scale: f64, digits: usize) -> String {
        let d = &self.difference;
        match d.ci() {
            Some((low, high)) => format!(
                "{:+.digits$} [{:+.digits$}, {:+.digits$}]",
                d.mean * scale,
                low * scale,
                high * scale
            ),
            None => format!("{:+.digits$} (one seed)", d.mean * scale),
        }
    }
}

/// A table cell: `mean ± 95 % CI`, or "–" when nothing was measured.
pub fn cell(m: Option<MeanStd>, scale: f64, digits: usize) -> String {
    m.map_or_else(|| "–".to_owned(), |m| m.format(scale, digits))
}

/// A single measurement's cell (one seed), or "–".
pub fn value(v: Option<f64>, scale: f64, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{:.digits$}", v * scale),
        _ => "–".to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_std() {
        let m = MeanStd::of([2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).expect("finite values");
        assert!((m.mean - 5.0).abs() < 1e-12);
        // Σ(x − 5)² = 32, n − 1 = 7.
        assert!((m.std - (32.0f64 / 7.0).sqrt()).abs() < 1e-12);
        assert_eq!(m.n, 8);
        // t(0.975, 7) = 2.3646; 2.3646 × 2.138 / √8 = 1.787.
        let h = m.ci_half_width().expect("eight values");
        assert!((h - 2.364_624 * m.std / 8f64.sqrt()).abs() < 1e-5, "{h}");
        assert_eq!(m.format(1.0, 2), "5.00 ± 1.79");
    }

    #[test]
    fn t_quantiles_match_the_tables() {
        // Two values: t(0.975, 1) = 12.706; many: close to the normal's 1.96.
        let two = MeanStd::of([0.0, 1.0]).expect("two values");
        let h = two.ci_half_width().expect("an interval");
        assert!((h - 12.706_2 * two.std / 2f64.sqrt()).abs() < 1e-3, "{h}");
        let many = MeanStd::of((0..1000).map(f64::from)).expect("values");
        let h = many.ci_half_width().expect("an interval");
        assert!(
            (h - 1.962_3 * many.std / 1000f64.sqrt()).abs() < 1e-3,
            "{h}"
        );
    }

    #[test]
    fn paired_differences_decide_only_when_the_interval_excludes_zero() {
        // A is 0.1 below B on every seed, give or take 0.01: A beats B.
        let beats =
            Paired::of([(0.20, 0.30), (0.31, 0.40), (0.10, 0.21), (0.5, 0.6)]).expect("pairs");
        assert_eq!(beats.verdict, Verdict::Beats);
        assert!((beats.difference.mean + 0.1).abs() < 1e-12);
        // The mirror image loses.
        let loses = Paired::of([(0.30, 0.20), (0.40, 0.31), (0.21, 0.10)]).expect("pairs");
        assert_eq!(loses.verdict, Verdict::Loses);
        // Better on average but not on every seed, widely: unresolved.
        let mixed = Paired::of([(0.1, 0.3), (0.4, 0.3), (0.2, 0.3)]).expect("pairs");
        assert!(mixed.difference.mean < 0.0);
        assert_eq!(mixed.verdict, Verdict::Unresolved);
        // One seed has no interval, so it never decides.
        let one = Paired::of([(0.0, 1.0)]).expect("a pair");
        assert_eq!(one.verdict, Verdict::Unresolved);
        assert_eq!(one.format(100.0, 1), "-100.0 (one seed)");
        // Pairs with a missing side are left out.
        assert_eq!(Paired::of([(f64::NAN, 1.0)]), None);
        assert!(
            beats.format(100.0, 1).starts_with("-10.0 ["),
            "{}",
            beats.format(100.0, 1)
        );
    }

    #[test]
    fn one_value_has_zero_spread_and_none_is_a_dash() {
        let m = MeanStd::of([0.125]).expect("one value");
        assert_eq!((m.mean, m.std, m.n), (0.125, 0.0, 1));
        assert_eq!(m.ci_half_width(), None);
        assert_eq!(m.format(100.0, 1), "12.5");
        assert_eq!(MeanStd::of([]), None);
        assert_eq!(cell(MeanStd::of([f64::NAN]), 1.0, 3), "–");
        assert_eq!(value(Some(0.5), 100.0, 1), "50.0");
        assert_eq!(value(None, 1.0, 3), "–");
    }

    #[test]
    fn non_finite_values_are_left_out() {
        let m = MeanStd::of([1.0, f64::NAN, 3.0, f64::INFINITY]).expect("two finite values");
        assert_eq!((m.mean, m.n), (2.0, 2));
    }
}
