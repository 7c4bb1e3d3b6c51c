//! FedAvg (McMahan et al. 2017) of parameter sets, weighted by each robot's sample count: the
//! shared encoder E between generator sub-rounds (PARL step 2), and the policy baseline of the
//! Table V comparison. Every set must hold exactly the same names and shapes.
//!
//! The counts and the tensors come from robots, so neither is trusted: a count is clipped to
//! [`MAX_WEIGHT_OVER_MEDIAN`] × the median count (one robot claiming `u64::MAX` samples
//! would otherwise own the average), a tensor holding NaN or ±∞ is refused, and
//! [`Aggregator::Median`] and [`Aggregator::TrimmedMean`] (coordinate-wise, Yin et al. 2018)
//! bound what one poisoned update can do at all.

use serde::{Deserialize, Serialize};

use crate::checkpoint::{ParameterSet, TensorSpecs, check_against};
use crate::error::{Error, Result};

/// A robot's sample count counts at most this many times the median count.
pub const MAX_WEIGHT_OVER_MEDIAN: u64 = 2;

/// How updates are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Aggregator {
    /// FedAvg: the mean weighted by (clipped) sample counts.
    #[default]
    Mean,
    /// Per coordinate, the median of the updates (unweighted): a minority of
    /// updates, however large, cannot move it past the honest ones' range.
    Median,
    /// Per coordinate, the mean after dropping the highest and the lowest
    /// value (unweighted; needs at least three updates).
    TrimmedMean,
}

/// Sample counts clipped to [`MAX_WEIGHT_OVER_MEDIAN`] × their median (the
/// mean of the two middle counts when there is an even number). With two
/// robots the median is their mean and nothing is clipped usefully: only a
/// robust [`Aggregator`] protects a pair.
pub fn clipped_weights(counts: &[u64]) -> Vec<u64> {
    let mut sorted = counts.to_vec();
    sorted.sort_unstable();
    let k = sorted.len();
    if k == 0 {
        return Vec::new();
    }
    let median = if k % 2 == 1 {
        u128::from(sorted[k / 2])
    } else {
        (u128::from(sorted[k / 2 - 1]) + u128::from(sorted[k / 2])) / 2
    };
    let cap = u64::try_from(median * u128::from(MAX_WEIGHT_OVER_MEDIAN)).unwrap_or(u64::MAX);
    counts.iter().map(|&n| n.min(cap)).collect()
}

/// Σ_i (n_i / Σ n) · θ_i for every tensor name, with clipped counts n_i.
/// `updates` are (parameters, sample count).
pub fn fedavg(updates: &[(ParameterSet, u64)]) -> Result<ParameterSet> {
    aggregate(updates, Aggregator::Mean)
}

/// The updates combined by `how` (sample counts matter only to [`Aggregator::Mean`]).
pub fn aggregate(updates: &[(ParameterSet, u64)], how: Aggregator) -> Result<ParameterSet> {
    let Some((first, _)) = updates.first() else {
        return Err(Error::FedAvg("no updates to average".into()));
    };
    let specs: TensorSpecs = first
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    for (i, (params, _)) in updates.iter().enumerate().skip(1) {
        check_against(&specs, params.iter(), &format!("update {i}"))?;
    }
    let weights = clipped_weights(&updates.iter().map(|(_, n)| *n).collect::<Vec<_>>());
    // u128: the sum of clipped u64 counts cannot overflow it.
    let total: u128 = weights.iter().map(|&n| u128::from(n)).sum();
    if how == Aggregator::Mean && total == 0 {
        return Err(Error::FedAvg("total sample count is 0".into()));
    }
    if how == Aggregator::TrimmedMean && updates.len() < 3 {
        return Err(Error::FedAvg(format!(
            "a trimmed mean drops the highest and lowest of each coordinate: it needs at least 3 updates, got {}",
            updates.len()
        )));
    }
    let mut out = ParameterSet::new();
    for name in specs.keys() {
        let values = updates
            .iter()
            .enumerate()
            .map(|(i, (params, _))| {
                let v = params[name]
                    .to_dtype(candle_core::DType::F64)?
                    .flatten_all()?
                    .to_vec1::<f64>()?;
                if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
                    return Err(Error::FedAvg(format!(
                        "update {i}: tensor {name} holds {bad}, not a finite number"
                    )));
                }
                Ok(v)
            })
            .collect::<Result<Vec<_>>>()?;
        let combined: Vec<f64> = match how {
            Aggregator::Mean => (0..values[0].len())
                .map(|c| {
                    values
                        .iter()
                        .zip(&weights)
                        .map(|(v, &n)| v[c] * (n as f64 / total as f64))
                        .sum()
                })
                .collect(),
            Aggregator::Median | Aggregator::TrimmedMean => (0..values[0].len())
                .map(|c| {
                    let mut column: Vec<f64> = values.iter().map(|v| v[c]).collect();
                    column.sort_by(f64::total_cmp);
                    let k = column.len();
                    if how == Aggregator::TrimmedMean {
                        column[1..k - 1].iter().sum::<f64>() / (k - 2) as f64
                    } else if k % 2 == 1 {
                        column[k / 2]
                    } else {
                        (column[k / 2 - 1] + column[k / 2]) / 2.
                    }
                })
                .collect(),
        };
        let shape = first[name].dims().to_vec();
        let tensor = candle_core::Tensor::from_vec(combined, shape, first[name].device())?;
        out.insert(name.clone(), tensor.to_dtype(first[name].dtype())?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    fn set(w: &[f32], b: f32) -> ParameterSet {
        let mut s = ParameterSet::new();
        s.insert("w".into(), Tensor::new(w, &Device::Cpu).expect("t"));
        s.insert("b".into(), Tensor::new(&[b], &Device::Cpu).expect("t"));
        s
    }

    #[test]
    fn weights_by_sample_count() -> anyhow::Result<()> {
        let avg = fedavg(&[(set(&[1., 2.], 0.), 1), (set(&[3., 6.], 4.), 3)])?;
        assert_eq!(avg["w"].to_vec1::<f32>()?, vec![2.5, 5.]);
        assert_eq!(avg["b"].to_vec1::<f32>()?, vec![3.]);
        // A robot with no samples does not move the average.
        let avg = fedavg(&[(set(&[1., 2.], 0.), 2), (set(&[9., 9.], 9.), 0)])?;
        assert_eq!(avg["w"].to_vec1::<f32>()?, vec![1., 2.]);
        Ok(())
    }

    #[test]
    fn mismatches_are_errors() {
        assert!(matches!(fedavg(&[]), Err(Error::FedAvg(_))));
        assert!(matches!(
            fedavg(&[(set(&[1.], 0.), 0)]),
            Err(Error::FedAvg(_))
        ));
        let r = fedavg(&[(set(&[1., 2.], 0.), 1), (set(&[1., 2., 3.], 0.), 1)]);
        assert!(matches!(r, Err(Error::ShapeMismatch { ref name, .. }) if name == "w"));
        let mut missing = set(&[1., 2.], 0.);
        missing.remove("b");
        let r = fedavg(&[(set(&[1., 2.], 0.), 1), (missing, 1)]);
        assert!(
            matches!(r, Err(Error::MissingTensor { ref name, ref source_name }) if name == "b" && source_name == "update 1")
        );
        let mut extra = set(&[1., 2.], 0.);
        extra.insert("x".into(), Tensor::new(&[1f32], &Device::Cpu).expect("t"));
        let r = fedavg(&[(set(&[1., 2.], 0.), 1), (extra, 1)]);
        assert!(matches!(r, Err(Error::UnexpectedTensor { .. })));
    }

    #[test]
    fn a_claimed_count_weighs_at_most_twice_the_median() -> anyhow::Result<()> {
        assert_eq!(clipped_weights(&[10, 20, 30]), vec![10, 20, 30]);
        assert_eq!(clipped_weights(&[100, 100, u64::MAX]), vec![100, 100, 200]);
        assert_eq!(
            clipped_weights(&[10, 20, 30, u64::MAX]),
            vec![10, 20, 30, 50]
        );
        assert_eq!(clipped_weights(&[1, 3]), vec![1, 3]);
        assert_eq!(clipped_weights(&[100, u64::MAX]), vec![100, u64::MAX]);
        assert!(clipped_weights(&[]).is_empty());
        // u64::MAX samples neither panics nor wraps nor takes the average over.
        let avg = fedavg(&[
            (set(&[1., 1.], 1.), 100),
            (set(&[1., 1.], 1.), 100),
            (set(&[5., 5.], 5.), u64::MAX),
        ])?;
        assert_eq!(avg["b"].to_vec1::<f32>()?, vec![3.]);
        Ok(())
    }

    #[test]
    fn non_finite_tensors_are_refused_whatever_the_aggregator() {
        for how in [
            Aggregator::Mean,
            Aggregator::Median,
            Aggregator::TrimmedMean,
        ] {
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let r = aggregate(
                    &[
                        (set(&[1., 2.], 0.), 1),
                        (set(&[1., bad], 0.), 1),
                        (set(&[1., 2.], 0.), 1),
                    ],
                    how,
                );
                assert!(
                    matches!(r, Err(Error::FedAvg(ref m)) if m.contains("update 1: tensor w")),
                    "{how:?} {bad}: {r:?}"
                );
            }
        }
    }

    #[test]
    fn a_poisoning_robot_moves_the_mean_but_not_the_median_or_the_trimmed_mean()
    -> anyhow::Result<()> {
        // Three honest robots near 1.0, one sending 1e6 with a large claimed count.
        let honest = [0.9f32, 1.0, 1.1];
        let mut updates: Vec<(ParameterSet, u64)> =
            honest.iter().map(|&x| (set(&[x, -x], x), 100)).collect();
        updates.push((set(&[1e6, -1e6], 1e6), 1_000_000));
        let mean = aggregate(&updates, Aggregator::Mean)?;
        assert!(
            mean["b"].to_vec1::<f32>()?[0] > 1e5,
            "FedAvg follows the poison"
        );
        for how in [Aggregator::Median, Aggregator::TrimmedMean] {
            let robust = aggregate(&updates, how)?;
            for (name, sign) in [("w", [1f32, -1.]), ("b", [1., 1.])] {
                for (c, v) in robust[name].to_vec1::<f32>()?.into_iter().enumerate() {
                    let v = v * sign[c];
                    assert!((0.9..=1.1).contains(&v), "{how:?} {name}[{c}] = {v}");
                }
            }
        }
        // The median of three is the middle update; the trimmed mean of
        // four drops the poison and the lowest.
        let three = aggregate(&updates[..3], Aggregator::Median)?;
        assert_eq!(three["b"].to_vec1::<f32>()?, vec![1.0]);
        let trimmed = aggregate(&updates, Aggregator::TrimmedMean)?;
        assert!((trimmed["b"].to_vec1::<f32>()?[0] - 1.05).abs() < 1e-6);
        assert!(matches!(
            aggregate(&updates[..2], Aggregator::TrimmedMean),
            Err(Error::FedAvg(_))
        ));
        Ok(())
    }
}
