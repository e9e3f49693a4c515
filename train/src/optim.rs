//! AdamW with global-norm gradient clipping and a state that can be saved and restored.
//!
//! candle-nn's `AdamW` keeps its moments private, so `--resume` could not continue exactly;
//! this one stores the first and second moments per named variable and the step count.
//! Weight decay is decoupled (Loshchilov & Hutter, PyTorch's `AdamW`) and applied to
//! variables of rank >= 2 only: biases, norm gains and scalars are not decayed.
//!
//! The step is one loop per variable over plain buffers (the moments live in `Vec<f32>`s, not
//! tensors): written with tensor ops it was about fourteen ops per variable, each allocating
//! and filling a buffer of the variable's size (docs/performance.md).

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
    /// First and second moments, row-major like `var`.
    m: Vec<f32>,
    v: Vec<f32>,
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
            if var.dtype() != DType::F32 {
                return Err(TrainError::Config(format!(
                    "AdamW: variable {name} is {:?}, only f32 is trained",
                    var.dtype()
                )));
            }
            let decay = var.rank() >= 2;
            let n = var.elem_count();
            slots.push(Slot {
                m: vec![0.0; n],
                v: vec![0.0; n],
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

    /// The variables this optimiser updates, as tensors (the gradients a step needs).
    pub fn var_tensors(&self) -> Vec<Tensor> {
        self.slots
            .iter()
            .map(|s| s.var.as_tensor().clone())
            .collect()
    }

    /// Number of trainable scalars.
    pub fn num_params(&self) -> usize {
        self.slots.iter().map(|s| s.var.elem_count()).sum()
    }

    /// The gradients of this optimiser's variables, flattened and summed over the stores (one
    /// per shard of the batch; None: unused in every forward pass).
    fn flat_grads(&self, stores: &[GradStore]) -> Result<Vec<Option<Vec<f32>>>, TrainError> {
        self.slots
            .iter()
            .map(|slot| {
                let mut sum: Option<Vec<f32>> = None;
                for g in stores.iter().filter_map(|s| s.get(slot.var.as_tensor())) {
                    let g = g.flatten_all()?.to_vec1::<f32>()?;
                    match &mut sum {
                        None => sum = Some(g),
                        Some(acc) => acc.iter_mut().zip(&g).for_each(|(a, b)| *a += b),
                    }
                }
                Ok(sum)
            })
            .collect()
    }

    /// Global L2 norm of the gradients of this optimiser's variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64, TrainError> {
        Ok(global_norm(&self.flat_grads(std::slice::from_ref(grads))?))
    }

    /// One AdamW step at learning rate `lr`, after clipping the gradients to the global norm.
    /// Variables without a gradient (unused in this forward pass) are left untouched.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<StepReport, TrainError> {
        self.step_summed(std::slice::from_ref(grads), lr)
    }

    /// [`AdamW::step`] on the sum of several gradient stores (the shards of one batch,
    /// [`crate::shards`]).
    pub fn step_summed(&mut self, stores: &[GradStore], lr: f64) -> Result<StepReport, TrainError> {
        let flat = self.flat_grads(stores)?;
        let grad_norm = global_norm(&flat);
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
        let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
        let inv_bias1 = (1.0 / (1.0 - c.beta1.powi(t))) as f32;
        let inv_bias2 = (1.0 / (1.0 - c.beta2.powi(t))) as f32;
        let (eps, lr32, clip) = (c.eps as f32, lr as f32, clip_scale as f32);
        for (slot, g) in self.slots.iter_mut().zip(flat) {
            let Some(g) = g else {
                continue;
            };
            let mut w = slot.var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let keep = if slot.decay && c.weight_decay > 0.0 {
                (1.0 - lr * c.weight_decay) as f32
            } else {
                1.0
            };
            for (((w, m), v), &g) in w.iter_mut().zip(&mut slot.m).zip(&mut slot.v).zip(&g) {
                let g = g * clip;
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                let update = (*m * inv_bias1) / ((*v * inv_bias2).sqrt() + eps);
                *w = *w * keep - lr32 * update;
            }
            let device = slot.var.device().clone();
            slot.var
                .set(&Tensor::from_vec(w, slot.var.shape(), &device)?)?;
        }
        Ok(StepReport {
            grad_norm,
            clip_scale,
        })
    }

    /// The moments as named tensors (`m.<name>`, `v.<name>`) for the state file.
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>, TrainError> {
        let mut out = HashMap::with_capacity(self.slots.len() * 2);
        for slot in &self.slots {
            let device = slot.var.device();
            for (prefix, moment) in [("m", &slot.m), ("v", &slot.v)] {
                let t = Tensor::from_slice(moment, slot.var.shape(), device)?;
                out.insert(format!("{prefix}.{}", slot.name), t);
            }
        }
        Ok(out)
    }

    /// Writes the moments to a safetensors file (atomically).
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let tensors = self.state_tensors()?;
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
        for slot in &mut self.slots {
            let dims = slot.var.dims().to_vec();
            for (prefix, moment) in [("m", &mut slot.m), ("v", &mut slot.v)] {
                let key = format!("{prefix}.{}", slot.name);
                let t = tensors
                    .get(&key)
                    .ok_or_else(|| TrainError::OptimizerState {
                        path: path.to_path_buf(),
                        detail: format!("missing tensor {key}"),
                    })?;
                if t.dims() != dims.as_slice() {
                    return Err(TrainError::OptimizerState {
                        path: path.to_path_buf(),
                        detail: format!(
                            "{key} has shape {:?}, the model expects {:?}",
                            t.dims(),
                            dims
                        ),
                    });
                }
                *moment = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
            }
        }
        self.step = step;
        Ok(())
    }
}

/// The L2 norm over all buffers (accumulated in f64).
fn global_norm(flat: &[Option<Vec<f32>>]) -> f64 {
    flat.iter()
        .flatten()
        .flat_map(|g| g.iter())
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt()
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
