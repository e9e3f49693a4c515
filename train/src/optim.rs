//! AdamW with global-norm gradient clipping and a state that can be saved and restored.
//!
//! candle-nn's `AdamW` keeps its moments private, so `--resume` could not continue exactly;
//! this one stores the first and second moments per named variable and the step count.
//! Weight decay is decoupled (Loshchilov & Hutter, PyTorch's `AdamW`) and applied to
//! variables of rank >= 2 only: biases, norm gains and scalars are not decayed.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

use crate::error::TrainError;

/// Hyper-parameters of AdamW (the learning rate comes from the schedule at each step).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Global L2 norm the gradients are clipped to; `None` disables clipping.
    pub clip_norm: Option<f64>,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
            clip_norm: Some(10.0),
        }
    }
}

#[derive(Debug)]
struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
    decay: bool,
}

/// What one optimiser step did (for logging).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Factor the gradients were multiplied by (1 when not clipped).
    pub clip_scale: f64,
}

/// AdamW over a fixed, named set of variables.
#[derive(Debug)]
pub struct AdamW {
    slots: Vec<Slot>,
    cfg: AdamWConfig,
    step: u64,
}

impl AdamW {
    /// Creates the optimiser; the variables are sorted by name so the state file is stable.
    pub fn new(mut vars: Vec<(String, Var)>, cfg: AdamWConfig) -> Result<Self, TrainError> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let mut slots = Vec::with_capacity(vars.len());
        for (name, var) in vars {
            let zeros = || Var::zeros(var.shape(), DType::F32, var.device());
            let decay = var.rank() >= 2;
            slots.push(Slot {
                m: zeros()?,
                v: zeros()?,
                name,
                var,
                decay,
            });
        }
        Ok(Self {
            slots,
            cfg,
            step: 0,
        })
    }

    /// Optimiser steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// Number of trainable scalars.
    pub fn num_params(&self) -> usize {
        self.slots.iter().map(|s| s.var.elem_count()).sum()
    }

    /// Global L2 norm of the gradients of this optimiser's variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64, TrainError> {
        let mut total = 0f64;
        for slot in &self.slots {
            if let Some(g) = grads.get(slot.var.as_tensor()) {
                total += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
        }
        Ok(total.sqrt())
    }

    /// One AdamW step at learning rate `lr`, after clipping the gradients to the global norm.
    /// Variables without a gradient (unused in this forward pass) are left untouched.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<StepReport, TrainError> {
        let grad_norm = self.grad_norm(grads)?;
        if !grad_norm.is_finite() {
            return Err(TrainError::NonFiniteGradient { step: self.step });
        }
        let clip_scale = match self.cfg.clip_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        self.step += 1;
        let t = self.step as i32;
        let c = self.cfg;
        let bias1 = 1.0 - c.beta1.powi(t);
        let bias2 = 1.0 - c.beta2.powi(t);
        for slot in &self.slots {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            let g = if clip_scale < 1.0 {
                (g * clip_scale)?
            } else {
                g.clone()
            };
            let m = ((slot.m.as_tensor() * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
            let v = ((slot.v.as_tensor() * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let m_hat = (&m / bias1)?;
            let v_hat = (&v / bias2)?;
            let update = (m_hat / (v_hat.sqrt()? + c.eps)?)?;
            let decayed = if slot.decay && c.weight_decay > 0.0 {
                (slot.var.as_tensor() * (1.0 - lr * c.weight_decay))?
            } else {
                slot.var.as_tensor().clone()
            };
            slot.var.set(&(decayed - (update * lr)?)?)?;
            slot.m.set(&m)?;
            slot.v.set(&v)?;
        }
        Ok(StepReport {
            grad_norm,
            clip_scale,
        })
    }

    /// The moments as named tensors (`m.<name>`, `v.<name>`) for the state file.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::with_capacity(self.slots.len() * 2);
        for slot in &self.slots {
            out.insert(format!("m.{}", slot.name), slot.m.as_tensor().clone());
            out.insert(format!("v.{}", slot.name), slot.v.as_tensor().clone());
        }
        out
    }

    /// Writes the moments to a safetensors file (atomically).
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let tensors = self.state_tensors();
        crate::atomic::write_with(path, |tmp| {
            candle_core::safetensors::save(&tensors, tmp).map_err(TrainError::from)
        })
    }

    /// Restores the moments written by [`AdamW::save`] and the step count.
    pub fn load(&mut self, path: &Path, step: u64) -> Result<(), TrainError> {
        let device = self
            .slots
            .first()
            .map(|s| s.var.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        let tensors = candle_core::safetensors::load(path, &device)?;
        for slot in &self.slots {
            for (prefix, var) in [("m", &slot.m), ("v", &slot.v)] {
                let key = format!("{prefix}.{}", slot.name);
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| TrainError::OptimizerState {
                        path: path.to_path_buf(),
                        detail: format!("missing tensor {key}"),
                    })?;
                if t.dims() != var.dims() {
                    return Err(TrainError::OptimizerState {
                        path: path.to_path_buf(),
                        detail: format!(
                            "{key} has shape {:?}, the model expects {:?}",
                            t.dims(),
                            var.dims()
                        ),
                    });
                }
                var.set(t)?;
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn quadratic_grads(x: &Var) -> GradStore {
        // loss = sum((x - 3)^2)
        let loss = (x.as_tensor() - 3.0)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        loss.backward().unwrap()
    }

    #[test]
    fn adamw_minimises_a_quadratic() {
        let x = Var::zeros((2, 2), DType::F32, &Device::Cpu).unwrap();
        let cfg = AdamWConfig {
            weight_decay: 0.0,
            clip_norm: None,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], cfg).unwrap();
        for _ in 0..500 {
            let g = quadratic_grads(&x);
            opt.step(&g, 0.05).unwrap();
        }
        let vals: Vec<f32> = x.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        for v in vals {
            assert!((v - 3.0).abs() < 1e-2, "{v}");
        }
    }

    #[test]
    fn first_step_matches_the_closed_form() {
        // After one step Adam moves every coordinate by lr * sign(g) (bias-corrected).
        let x = Var::from_slice(&[1.0f32, -2.0], 2, &Device::Cpu).unwrap();
        let cfg = AdamWConfig {
            weight_decay: 0.0,
            clip_norm: None,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], cfg).unwrap();
        opt.step(&quadratic_grads(&x), 0.1).unwrap();
        let vals: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!((vals[0] - 1.1).abs() < 1e-5, "{vals:?}");
        assert!((vals[1] - -1.9).abs() < 1e-5, "{vals:?}");
    }

    #[test]
    fn clipping_limits_the_global_norm() {
        let x = Var::zeros(4, DType::F32, &Device::Cpu).unwrap();
        let cfg = AdamWConfig {
            clip_norm: Some(1.0),
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], cfg).unwrap();
        let g = quadratic_grads(&x);
        // gradient = 2 * (0 - 3) per coordinate -> norm 12
        let report = opt.step(&g, 0.1).unwrap();
        assert!((report.grad_norm - 12.0).abs() < 1e-4);
        assert!((report.clip_scale - 1.0 / 12.0).abs() < 1e-4);
    }

    #[test]
    fn weight_decay_skips_vectors_and_shrinks_matrices() {
        let w = Var::ones((2, 2), DType::F32, &Device::Cpu).unwrap();
        let b = Var::ones(2, DType::F32, &Device::Cpu).unwrap();
        let cfg = AdamWConfig {
            weight_decay: 0.5,
            clip_norm: None,
            ..Default::default()
        };
        let mut opt =
            AdamW::new(vec![("w".into(), w.clone()), ("b".into(), b.clone())], cfg).unwrap();
        // d/dx sum(x) = 1: Adam's first step moves every coordinate by exactly lr; the decay
        // multiplies matrices by (1 - lr * wd) first.
        let loss = (w.as_tensor().sum_all().unwrap() + b.as_tensor().sum_all().unwrap()).unwrap();
        let g = loss.backward().unwrap();
        opt.step(&g, 0.1).unwrap();
        let wv: Vec<f32> = w.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let bv: Vec<f32> = b.as_tensor().to_vec1().unwrap();
        assert!((wv[0] - 0.85).abs() < 1e-5, "{wv:?}");
        assert!((bv[0] - 0.9).abs() < 1e-5, "{bv:?}");
    }

    #[test]
    fn state_round_trips_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("opt.safetensors");
        let make = || {
            let x = Var::from_slice(&[0.5f32, 1.5, -1.0], 3, &Device::Cpu).unwrap();
            let opt = AdamW::new(vec![("x".into(), x.clone())], AdamWConfig::default()).unwrap();
            (x, opt)
        };
        let (xa, mut a) = make();
        for _ in 0..3 {
            a.step(&quadratic_grads(&xa), 0.01).unwrap();
        }
        a.save(&path).unwrap();
        let (xb, mut b) = make();
        xb.set(xa.as_tensor()).unwrap();
        b.load(&path, a.step_count()).unwrap();
        a.step(&quadratic_grads(&xa), 0.01).unwrap();
        b.step(&quadratic_grads(&xb), 0.01).unwrap();
        let va: Vec<f32> = xa.as_tensor().to_vec1().unwrap();
        let vb: Vec<f32> = xb.as_tensor().to_vec1().unwrap();
        assert_eq!(va, vb);
    }
}
