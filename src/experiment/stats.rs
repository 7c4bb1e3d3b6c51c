//! Mean ± standard deviation over seeds, as the report's tables print them.

use serde::Serialize;

/// Mean and sample standard deviation (n − 1 in the denominator; 0 for a
/// single value) of the finite values of a column.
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

    /// `mean ± std` scaled by `scale` (100 for percentages) with `digits`
    /// decimals.
    pub fn format(&self, scale: f64, digits: usize) -> String {
        format!(
            "{:.digits$} ± {:.digits$}",
            self.mean * scale,
            self.std * scale
        )
    }
}

/// A table cell: `mean ± std`, or "–" when nothing was measured.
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
        assert_eq!(m.format(1.0, 2), "5.00 ± 2.14");
    }

    #[test]
    fn one_value_has_zero_spread_and_none_is_a_dash() {
        let m = MeanStd::of([0.125]).expect("one value");
        assert_eq!((m.mean, m.std, m.n), (0.125, 0.0, 1));
        assert_eq!(m.format(100.0, 1), "12.5 ± 0.0");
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
