//! AdamW (Loshchilov & Hutter, decoupled weight decay, PyTorch's update order) with its state
//! in the open so that checkpoints hold it and a resumed run continues bit for bit; the
//! learning-rate schedule (linear warm-up, cosine decay); gradient clipping by global norm.

use crate::{Result, TrainError};
use candle_core::{backprop::GradStore, DType, Tensor, Var};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Optimiser settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Steps of linear warm-up from 0 to `lr`.
    pub warmup: usize,
    /// The cosine decays to `lr * min_lr_ratio` at the last step.
    pub min_lr_ratio: f64,
    /// Gradients are scaled down when their global L2 norm exceeds this (0: never).
    pub clip_norm: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            warmup: 20,
            min_lr_ratio: 0.05,
            clip_norm: 1.0,
        }
    }
}

/// Learning rate at `step` (0-based) of `total`: linear warm-up, then cosine decay.
pub fn learning_rate(cfg: &AdamWConfig, step: usize, total: usize) -> f64 {
    if step < cfg.warmup {
        return cfg.lr * (step + 1) as f64 / cfg.warmup as f64;
    }
    let span = total.saturating_sub(cfg.warmup).max(1);
    let p = ((step - cfg.warmup) as f64 / span as f64).min(1.0);
    let min = cfg.lr * cfg.min_lr_ratio;
    min + (cfg.lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}

/// The optimiser's moments by parameter key.
#[derive(Debug, Default)]
pub struct AdamW {
    pub config: AdamWConfig,
    /// Updates applied so far (for the bias correction).
    pub t: u64,
    pub m: BTreeMap<String, Tensor>,
    pub v: BTreeMap<String, Tensor>,
}

/// What one step did.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct StepInfo {
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Parameters that received no gradient this step (frozen by the graph).
    pub without_grad: usize,
}

impl AdamW {
    pub fn new(config: AdamWConfig) -> Self {
        AdamW {
            config,
            ..Default::default()
        }
    }

    /// One update of `vars` with the gradients in `grads` at learning rate `lr`. Parameters with
    /// no gradient are left alone (and counted).
    pub fn step(&mut self, vars: &[(&str, &Var)], grads: &GradStore, lr: f64) -> Result<StepInfo> {
        let mut sq = 0f64;
        let mut present = Vec::with_capacity(vars.len());
        for (k, v) in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let s = g
                    .to_dtype(DType::F64)?
                    .sqr()?
                    .sum_all()?
                    .to_scalar::<f64>()?;
                if !s.is_finite() {
                    return Err(TrainError::Invalid(format!(
                        "the gradient of `{k}` is not finite: the step is refused"
                    )));
                }
                sq += s;
                present.push((*k, *v, g.clone()));
            }
        }
        let norm = sq.sqrt();
        let clip = if self.config.clip_norm > 0.0 && norm > self.config.clip_norm {
            self.config.clip_norm / (norm + 1e-6)
        } else {
            1.0
        };
        self.t += 1;
        let c = &self.config;
        let bc1 = 1.0 - c.beta1.powi(self.t as i32);
        let bc2 = 1.0 - c.beta2.powi(self.t as i32);
        for (k, var, g) in &present {
            let g = (g * clip)?;
            let m = match self.m.get(*k) {
                Some(m) => ((m * c.beta1)? + (&g * (1.0 - c.beta1))?)?,
                None => (&g * (1.0 - c.beta1))?,
            };
            let v = match self.v.get(*k) {
                Some(v) => ((v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?,
                None => (g.sqr()? * (1.0 - c.beta2))?,
            };
            let mhat = (&m / bc1)?;
            let vhat = (&v / bc2)?;
            let upd = mhat.div(&(vhat.sqrt()? + c.eps)?)?;
            let p = var.as_tensor();
            // Decoupled decay, then the Adam step (PyTorch's order).
            let decayed = (p * (1.0 - lr * c.weight_decay))?;
            var.set(&(decayed - (upd * lr)?)?)?;
            self.m.insert(k.to_string(), m.detach());
            self.v.insert(k.to_string(), v.detach());
        }
        Ok(StepInfo {
            lr,
            grad_norm: norm,
            without_grad: vars.len() - present.len(),
        })
    }

    /// The moments as named tensors (`adam.m.KEY`, `adam.v.KEY`) for a checkpoint.
    pub fn state_tensors(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (k, t) in &self.m {
            out.insert(format!("adam.m.{k}"), t.clone());
        }
        for (k, t) in &self.v {
            out.insert(format!("adam.v.{k}"), t.clone());
        }
        out
    }

    /// Restores the moments from checkpoint tensors (those under `adam.`).
    pub fn load_state(&mut self, tensors: &std::collections::HashMap<String, Tensor>, t: u64) {
        self.t = t;
        self.m.clear();
        self.v.clear();
        for (k, v) in tensors {
            if let Some(p) = k.strip_prefix("adam.m.") {
                self.m.insert(p.to_string(), v.clone());
            } else if let Some(p) = k.strip_prefix("adam.v.") {
                self.v.insert(p.to_string(), v.clone());
            }
        }
    }
}
