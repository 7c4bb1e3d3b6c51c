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
    fused: bool,
}

/// The fused kernels need CPU f32 tensors, contiguous (moments, variable, gradient).
fn fused_applies(slot: &Slot, g: &Tensor) -> bool {
    let ok = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous();
    ok(slot.var.as_tensor()) && ok(&slot.m) && ok(&slot.v) && ok(g)
}

/// One Adam step of `slot` in place: both moments, then the variable (three passes, no
/// temporaries). The moments are private to the slot (never shared: [`Adam::state`] and
/// [`Adam::load_state`] copy), so updating them in place is safe.
fn fused_update(slot: &Slot, g: &Tensor, cfg: &AdamConfig, bias1: f64, bias2: f64) -> Result<()> {
    use crate::ops::fast::adam::{MomentUpdate, ParamUpdate};
    let moment = |beta: f64, square: bool| MomentUpdate {
        beta: beta as f32,
        square,
    };
    slot.m.inplace_op2(g, &moment(cfg.beta1, false))?;
    slot.v.inplace_op2(g, &moment(cfg.beta2, true))?;
    let update = ParamUpdate {
        lr: cfg.lr as f32,
        bias1: bias1 as f32,
        bias2: bias2 as f32,
        eps: cfg.eps as f32,
        weight_decay: cfg.weight_decay as f32,
    };
    slot.var.as_tensor().inplace_op3(&slot.m, &slot.v, &update)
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
            fused: crate::ops::backend() == crate::ops::Backend::Fast,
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
        let fused = self.fused;
        for slot in &mut self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            if fused && fused_applies(slot, g) {
                fused_update(slot, g, &self.cfg, bias1, bias2)?;
                continue;
            }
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

    /// Whether CPU f32 variables are updated by the fused in-place kernels
    /// ([`crate::ops::fast::adam`]; default: with the fast ops backend) or by Candle ops.
    pub fn set_fused(&mut self, fused: bool) {
        self.fused = fused;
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
            // Copies: the fused step updates the moments in place.
            out.insert(format!("m.{}", s.name), s.m.copy()?);
            out.insert(format!("v.{}", s.name), s.v.copy()?);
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
            // A copy, never the caller's storage: the fused step updates moments in place.
            t.to_dtype(like.dtype())?.to_device(like.device())?.copy()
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

    /// Runs `steps` Adam steps on a fixed quadratic with the fused kernels or Candle ops.
    fn run_adam(fused: bool, cfg: AdamConfig, steps: usize) -> anyhow::Result<(Vec<f32>, Adam)> {
        let mut map = VarMap::new();
        let init = candle_nn::Init::Uniform { lo: -1., up: 1. };
        let x = map.get((3, 5), "x", init, DType::F32, &Device::Cpu)?;
        // Deterministic values (VarMap's init is random): overwrite.
        let start: Vec<f32> = (0..15).map(|i| ((i as f32) * 0.7).sin()).collect();
        map.set_one("x", Tensor::from_vec(start, (3, 5), &Device::Cpu)?)?;
        let target = Tensor::arange(0f32, 15., &Device::Cpu)?.reshape((3, 5))?;
        let mut opt = Adam::new(&[("p", &map)], cfg)?;
        opt.set_fused(fused);
        for _ in 0..steps {
            let loss = (&x - &target)?.sqr()?.sum_all()?;
            opt.backward_step(&loss)?;
        }
        Ok((x.flatten_all()?.to_vec1()?, opt))
    }

    #[test]
    fn fused_adam_matches_the_candle_op_composition() -> anyhow::Result<()> {
        let cfgs = [
            AdamConfig::default().with_lr(0.05),
            AdamConfig::pix2pix(),
            AdamConfig {
                weight_decay: 0.01,
                ..AdamConfig::default()
            },
        ];
        for cfg in cfgs {
            let (fused, fo) = run_adam(true, cfg, 7)?;
            let (plain, po) = run_adam(false, cfg, 7)?;
            for (a, b) in fused.iter().zip(&plain) {
                assert!(
                    (a - b).abs() <= 1e-4 * (1. + b.abs()),
                    "{cfg:?}: {a} vs {b}"
                );
            }
            let (fs, ps) = (fo.state()?, po.state()?);
            for key in ["m.p.x", "v.p.x"] {
                let a: Vec<f32> = fs[key].flatten_all()?.to_vec1()?;
                let b: Vec<f32> = ps[key].flatten_all()?.to_vec1()?;
                for (a, b) in a.iter().zip(&b) {
                    assert!(
                        (a - b).abs() <= 1e-4 * b.abs().max(1e-3),
                        "{key}: {a} vs {b}"
                    );
                }
            }
        }
        Ok(())
    }

    #[test]
    fn fused_adam_state_is_a_snapshot() -> anyhow::Result<()> {
        let (_, mut opt) = run_adam(true, AdamConfig::default(), 2)?;
        let state = opt.state()?;
        let before: Vec<f32> = state["m.p.x"].flatten_all()?.to_vec1()?;
        let grads = {
            let x = opt.slots[0].var.as_tensor().clone();
            x.sqr()?.sum_all()?.backward()?
        };
        opt.step(&grads)?;
        let after: Vec<f32> = state["m.p.x"].flatten_all()?.to_vec1()?;
        assert_eq!(before, after, "a step changed an exported moment");
        let now: Vec<f32> = opt.state()?["m.p.x"].flatten_all()?.to_vec1()?;
        assert_ne!(before, now, "the step did not move the moment");
        Ok(())
    }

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
