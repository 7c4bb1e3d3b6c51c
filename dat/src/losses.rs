//! The Pix2PixHD objective (paper equations 4 and 5): LSGAN terms summed over the three scales
//! and the feature-matching loss, λ = 10.

use candle_core::{Result, Tensor};

use crate::discriminator::ScaleFeatures;

/// Σ_k MSE(D_k's patch map, target), target 1 for "real", 0 for "fake".
pub fn lsgan_loss(outputs: &ScaleFeatures, target_real: bool) -> Result<Tensor> {
    let target = if target_real { 1. } else { 0. };
    let mut total: Option<Tensor> = None;
    for f in outputs {
        let Some(pred) = f.last() else {
            candle_core::bail!("discriminator without layers")
        };
        let l = (pred - target)?.sqr()?.mean_all()?;
        total = Some(match total {
            None => l,
            Some(t) => (t + l)?,
        });
    }
    total.ok_or_else(|| candle_core::Error::Msg("no discriminator scales".into()))
}

/// Equation 4 summed over scales (equation 5's λ·Σ_k L_FM): mean absolute difference of every
/// intermediate layer (all but the patch map), weighted (1/num_D)·(4/(n_layers+1))·λ as in
/// Pix2PixHD. `real` should be detached.
pub fn feature_matching_loss(
    fake: &ScaleFeatures,
    real: &ScaleFeatures,
    lambda: f64,
) -> Result<Tensor> {
    let num_d = fake.len() as f64;
    let mut total: Option<Tensor> = None;
    for (f, r) in fake.iter().zip(real) {
        let intermediate = f.len().saturating_sub(1);
        let w = lambda / num_d * 4. / intermediate.max(1) as f64;
        for (a, b) in f.iter().zip(r).take(intermediate) {
            let l = (crate::ops::mean_abs_diff(a, b)? * w)?;
            total = Some(match total {
                None => l,
                Some(t) => (t + l)?,
            });
        }
    }
    total.ok_or_else(|| candle_core::Error::Msg("no intermediate features".into()))
}
