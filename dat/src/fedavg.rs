//! FedAvg (McMahan et al. 2017) of parameter sets, weighted by each robot's sample count: the
//! shared encoder E between generator sub-rounds (PARL step 2), and the policy baseline of the
//! Table V comparison. Every set must hold exactly the same names and shapes.

use crate::checkpoint::{ParameterSet, TensorSpecs, check_against};
use crate::error::{Error, Result};

/// Σ_i (n_i / Σ n) · θ_i for every tensor name. `updates` are (parameters, sample count).
pub fn fedavg(updates: &[(ParameterSet, u64)]) -> Result<ParameterSet> {
    let Some((first, _)) = updates.first() else {
        return Err(Error::FedAvg("no updates to average".into()));
    };
    let total: u64 = updates.iter().map(|(_, n)| *n).sum();
    if total == 0 {
        return Err(Error::FedAvg("total sample count is 0".into()));
    }
    let specs: TensorSpecs = first
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    for (i, (params, _)) in updates.iter().enumerate().skip(1) {
        check_against(&specs, params.iter(), &format!("update {i}"))?;
    }
    let mut out = ParameterSet::new();
    for name in specs.keys() {
        let mut acc: Option<candle_core::Tensor> = None;
        for (params, n) in updates {
            let t = params[name].to_dtype(candle_core::DType::F64)?;
            let term = (t * (*n as f64 / total as f64))?;
            acc = Some(match acc {
                None => term,
                Some(a) => (a + term)?,
            });
        }
        if let Some(a) = acc {
            out.insert(name.clone(), a.to_dtype(first[name].dtype())?);
        }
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
}
