//! Adam with state that can be saved and restored, so that a resumed training run continues
//! exactly where it stopped (Candle's `AdamW` keeps its moments private and defaults to weight
//! decay 0.01; Pix2PixHD uses plain Adam, lr 2e-4, β = (0.5, 0.999)).

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};
use candle_nn::VarMap;
use serde::Deserialize;

/// Adam hyper-parameters; `weight_decay` is decoupled (AdamW) and 0 for plain Adam.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl AdamConfig {
    /// Pix2PixHD's generator and discriminator optimiser.
    pub const fn pix2pix() -> Self {
        Self {
            lr: 2e-4,
            beta1: 0.5,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.,
        }
    }

    pub const fn with_lr(self, lr: f64) -> Self {
        Self { lr, ..self }
    }
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.,
        }
    }
}

#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
}

/// Adam over every variable of one or more `VarMap`s, ordered by name.
#[derive(Debug)]
pub struct Adam {
    slots: Vec<Slot>,
    step: u64,
    cfg: AdamConfig,
}

impl Adam {
    /// Optimises all variables of `maps`; names are prefixed with the map's label so that two
    /// maps with equal names keep separate moments (`("encoder", &e), ("head", &h)`).
    pub fn new(maps: &[(&str, &VarMap)], cfg: AdamConfig) -> Result<Self> {
        let mut slots = Vec::new();
        for (label, map) in maps {
            let data = map
                .data()
                .lock()
                .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
            for (name, var) in data.iter() {
                slots.push(Slot {
                    name: format!("{label}.{name}"),
                    var: var.clone(),
                    m: var.zeros_like()?,
                    v: var.zeros_like()?,
                });
            }
        }
        slots.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(Self {
            slots,
            step: 0,
            cfg,
        })
    }

    pub fn config(&self) -> AdamConfig {
        self.cfg
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// One Adam update from `grads`; variables without a gradient keep their value.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.cfg;
        let bias1 = 1. - beta1.powi(self.step as i32);
        let bias2 = 1. - beta2.powi(self.step as i32);
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            slot.m = ((&slot.m * beta1)? + (g * (1. - beta1))?)?;
            slot.v = ((&slot.v * beta2)? + (g.sqr()? * (1. - beta2))?)?;
            let m_hat = (&slot.m / bias1)?;
            let v_hat = (&slot.v / bias2)?;
            let update = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let mut next = (slot.var.as_tensor() - (update * lr)?)?;
            if weight_decay > 0. {
                next = (next - (slot.var.as_tensor() * (lr * weight_decay))?)?;
            }
            slot.var.set(&next)?;
        }
        Ok(())
    }

    /// `loss.backward()` then [`Self::step`].
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// Moments (`m.<name>`, `v.<name>`) and the step counter (`step`), for a checkpoint.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for s in &self.slots {
            out.insert(format!("m.{}", s.name), s.m.clone());
            out.insert(format!("v.{}", s.name), s.v.clone());
        }
        let dev = self
            .slots
            .first()
            .map(|s| s.var.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        out.insert(
            "step".into(),
            Tensor::new(&[self.step as i64], &dev)?.to_dtype(DType::I64)?,
        );
        Ok(out)
    }

    /// Restores [`Self::state`]; every moment must be present with the variable's shape.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        let get = |key: &str, like: &Tensor| -> Result<Tensor> {
            let t = state
                .get(key)
                .ok_or_else(|| candle_core::Error::Msg(format!("optimiser state lacks `{key}`")))?;
            if t.shape() != like.shape() {
                candle_core::bail!(
                    "optimiser state `{key}` has shape {:?}, expected {:?}",
                    t.shape(),
                    like.shape()
                )
            }
            t.to_dtype(like.dtype())?.to_device(like.device())
        };
        for s in &mut self.slots {
            s.m = get(&format!("m.{}", s.name), s.var.as_tensor())?;
            s.v = get(&format!("v.{}", s.name), s.var.as_tensor())?;
        }
        let step = state
            .get("step")
            .ok_or_else(|| candle_core::Error::Msg("optimiser state lacks `step`".into()))?;
        self.step = step
            .flatten_all()?
            .to_vec1::<i64>()?
            .first()
            .copied()
            .unwrap_or(0) as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adam_minimises_a_quadratic_and_matches_the_closed_form_first_step() -> anyhow::Result<()> {
        let map = VarMap::new();
        let x = map.get(2, "x", candle_nn::Init::Const(3.), DType::F32, &Device::Cpu)?;
        let mut opt = Adam::new(&[("p", &map)], AdamConfig::default().with_lr(0.1))?;
        let loss = x.sqr()?.sum_all()?;
        opt.backward_step(&loss)?;
        // The first Adam step moves every coordinate by exactly lr (up to eps).
        let after: Vec<f32> = x.to_vec1()?;
        assert!(after.iter().all(|v| (v - 2.9).abs() < 1e-5), "{after:?}");
        for _ in 0..300 {
            let loss = x.sqr()?.sum_all()?;
            opt.backward_step(&loss)?;
        }
        let end: Vec<f32> = x.to_vec1()?;
        assert!(end.iter().all(|v| v.abs() < 0.05), "{end:?}");
        let state = opt.state()?;
        let mut fresh = Adam::new(&[("p", &map)], AdamConfig::default())?;
        fresh.load_state(&state)?;
        assert_eq!(fresh.step_count(), 301);
        Ok(())
    }
}
