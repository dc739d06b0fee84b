//! `[optimizer]`: AdamW, clipping and the learning-rate schedule.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use super::positive;

/// How the learning rate moves over a run (per iteration, after the warm-up).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// Multiplied by `lr_gamma` every `lr_step` iterations (the released code's StepLR).
    Step,
    /// Half a cosine from `lr` down to 0 at the run's last step.
    Cosine,
}

/// AdamW with global gradient-norm clipping and a per-iteration learning-rate schedule (the
/// released step decay by default). Epsilon defaults to PyTorch's 1e-8 (burn's own default is
/// 1e-5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimizerSection {
    pub lr: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
    /// Global L2 norm the gradients are scaled down to (0 disables clipping).
    pub grad_clip_norm: f64,
    pub schedule: LrSchedule,
    /// `step`: the learning rate is multiplied by `lr_gamma` every `lr_step` iterations.
    pub lr_step: usize,
    pub lr_gamma: f64,
    /// Iterations of a linear ramp from `lr / warmup_steps` up to `lr` (0: none).
    pub warmup_steps: usize,
}

impl OptimizerSection {
    /// The checks of `[optimizer]`; the error names the key.
    pub fn validate(&self) -> Result<()> {
        positive(self.lr, "optimizer.lr")?;
        positive(self.epsilon, "optimizer.epsilon")?;
        for (v, k) in [(self.beta1, "beta1"), (self.beta2, "beta2")] {
            if !(0.0..1.0).contains(&v) {
                bail!("optimizer.{k}: must be in [0, 1), got {v}");
            }
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            bail!(
                "optimizer.weight_decay: must be a non-negative number, got {}",
                self.weight_decay
            );
        }
        if !(self.grad_clip_norm.is_finite() && self.grad_clip_norm >= 0.0) {
            bail!(
                "optimizer.grad_clip_norm: must be a non-negative number (0 disables), got {}",
                self.grad_clip_norm
            );
        }
        if self.lr_step == 0 {
            bail!("optimizer.lr_step: must be at least 1");
        }
        if !(self.lr_gamma > 0.0 && self.lr_gamma <= 1.0) {
            bail!("optimizer.lr_gamma: must be in (0, 1], got {}", self.lr_gamma);
        }
        Ok(())
    }

    /// burn's AdamW with this section's moments, epsilon and decoupled weight decay (the
    /// learning rate and the clipping are applied per step by the trainer).
    pub fn adamw(&self) -> burn::optim::AdamWConfig {
        burn::optim::AdamWConfig::new()
            .with_beta_1(self.beta1 as f32)
            .with_beta_2(self.beta2 as f32)
            .with_epsilon(self.epsilon as f32)
            .with_weight_decay(self.weight_decay as f32)
    }

    /// The learning rate of iteration `step` (0-based) of a run of `total_steps`.
    pub fn learning_rate(&self, step: usize, total_steps: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        match self.schedule {
            LrSchedule::Step => self.lr * self.lr_gamma.powi((step / self.lr_step) as i32),
            LrSchedule::Cosine => {
                let span = total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
                let done = ((step - self.warmup_steps) as f64 / span).min(1.0);
                0.5 * self.lr * (1.0 + (std::f64::consts::PI * done).cos())
            }
        }
    }
}

impl Default for OptimizerSection {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            grad_clip_norm: 0.1,
            schedule: LrSchedule::Step,
            lr_step: 127_800,
            lr_gamma: 0.5,
            warmup_steps: 0,
        }
    }
}
