//! AdamW whose moments can be saved and restored, so that a training run
//! killed and resumed from its checkpoint continues as if never stopped.
//!
//! candle-nn's `AdamW` keeps its moment estimates private; this one follows
//! the same update (decoupled weight decay, bias-corrected moments):
//!
//! ```text
//! m = b1 m + (1 - b1) g;  v = b2 v + (1 - b2) g^2
//! theta = theta (1 - lr wd) - lr (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)
//! ```
//!
//! The MAPPO trainer (both networks) and the student trainer use it.
//!
//! # Layout
//! - [`AdamW`]: the optimiser over named variables of a `VarMap`;
//!   [`AdamW::save`] / [`AdamW::load`] write and read its moments and step
//!   count as safetensors.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;

use crate::error::{PolicyError, PolicyResult};

/// Hyperparameters of [`AdamW`] (PyTorch's defaults but the learning rate).
#[derive(Debug, Clone, Copy)]
pub struct AdamParams {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator floor.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

impl AdamParams {
    /// PyTorch's AdamW defaults with learning rate `lr` and decay `weight_decay`.
    pub fn new(lr: f64, weight_decay: f64) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        }
    }
}

struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

/// AdamW over every variable of a `VarMap`, in name order.
pub struct AdamW {
    slots: Vec<Slot>,
    t: u64,
    params: AdamParams,
}

impl AdamW {
    /// An optimiser with zero moments over the variables of `vm`.
    pub fn new(vm: &VarMap, params: AdamParams) -> PolicyResult<Self> {
        let data = vm
            .data()
            .lock()
            .map_err(|_| PolicyError::Config("var map lock poisoned".into()))?;
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let mut slots = Vec::with_capacity(names.len());
        for name in names {
            let var = data[name].clone();
            let zeros = || Var::zeros(var.shape(), var.dtype(), var.device());
            slots.push(Slot {
                name: name.clone(),
                m: zeros()?,
                v: zeros()?,
                var,
            });
        }
        Ok(Self {
            slots,
            t: 0,
            params,
        })
    }

    /// Optimiser steps taken.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// One step down the gradient of `loss`.
    pub fn backward_step(&mut self, loss: &Tensor) -> PolicyResult<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// One step with the gradients `grads` (clipped beforehand, say). The
    /// arithmetic is candle-nn's `AdamW` step, operation for operation, so
    /// a run that switched from it gives the same bits.
    pub fn step(&mut self, grads: &GradStore) -> PolicyResult<()> {
        self.t += 1;
        let p = self.params;
        let t = self.t as i32;
        let (c1, c2) = (1.0 - p.beta1.powi(t), 1.0 - p.beta2.powi(t));
        for s in &self.slots {
            let Some(g) = grads.get(&s.var) else {
                continue;
            };
            let m = ((s.m.as_tensor() * p.beta1)? + (g * (1.0 - p.beta1))?)?;
            let v = ((s.v.as_tensor() * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let upd = ((&m / c1)? / ((&v / c2)?.sqrt()? + p.eps)?)?;
            let next = ((s.var.as_tensor() * (1.0 - p.lr * p.weight_decay))? - (upd * p.lr)?)?;
            s.m.set(&m)?;
            s.v.set(&v)?;
            s.var.set(&next)?;
        }
        Ok(())
    }

    /// Writes the moments and the step count to `path` (safetensors).
    pub fn save(&self, path: &Path) -> PolicyResult<()> {
        let mut map = HashMap::new();
        for s in &self.slots {
            map.insert(format!("m.{}", s.name), s.m.as_tensor().clone());
            map.insert(format!("v.{}", s.name), s.v.as_tensor().clone());
        }
        map.insert(
            "step".to_string(),
            Tensor::new(&[self.t as f64], &Device::Cpu)?,
        );
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Restores what [`AdamW::save`] wrote; the variables must match by name and shape.
    pub fn load(&mut self, path: &Path) -> PolicyResult<()> {
        let bad = |reason: String| PolicyError::BadFile {
            path: path.to_path_buf(),
            reason,
        };
        let map =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| bad(e.to_string()))?;
        let get = |k: &str| {
            map.get(k)
                .ok_or_else(|| bad(format!("missing tensor `{k}`")))
        };
        for s in &self.slots {
            for (key, dst) in [
                (format!("m.{}", s.name), &s.m),
                (format!("v.{}", s.name), &s.v),
            ] {
                let t = get(&key)?;
                if t.shape() != dst.shape() {
                    return Err(bad(format!(
                        "`{key}` has shape {:?}, the model {:?}",
                        t.dims(),
                        dst.dims()
                    )));
                }
                dst.set(&t.to_dtype(DType::F32)?)?;
            }
        }
        let step = get("step")?.to_vec1::<f64>()?;
        self.t = step.first().copied().unwrap_or(0.0) as u64;
        Ok(())
    }
}
