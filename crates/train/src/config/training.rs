//! `[training]`: the loop's length, batch, workers and cadences.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// The training loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingSection {
    pub epochs: usize,
    pub batch_size: usize,
    /// Stop after this many optimisation steps in all (for short runs and benchmarks).
    pub max_steps: Option<usize>,
    /// Background threads preparing batches (samples, augmentation, pyramids).
    pub workers: usize,
    /// Prepared batches waiting for the model at most.
    pub queue: usize,
    /// Consecutive steps with a non-finite loss or gradient before training stops.
    pub max_nonfinite_steps: usize,
    /// Write the `last` checkpoint every this many steps (and at every epoch's end).
    pub checkpoint_every: usize,
    /// Validate every this many epochs.
    pub validate_every: usize,
    /// A checkpoint whose network weights this run starts from (fine-tuning, e.g. the demo
    /// model on a folder of object scans); its `[model]` must be this config's. The optimizer
    /// and the schedule start afresh.
    pub init: Option<std::path::PathBuf>,
}

impl Default for TrainingSection {
    fn default() -> Self {
        Self {
            epochs: 100,
            batch_size: 2,
            max_steps: None,
            workers: 1,
            queue: 4,
            max_nonfinite_steps: 10,
            checkpoint_every: 500,
            validate_every: 1,
            init: None,
        }
    }
}

impl TrainingSection {
    /// The checks of `[training]`; the error names the key.
    pub fn validate(&self) -> Result<()> {
        for (v, k) in [
            (self.epochs, "epochs"),
            (self.batch_size, "batch_size"),
            (self.workers, "workers"),
            (self.queue, "queue"),
            (self.max_nonfinite_steps, "max_nonfinite_steps"),
            (self.checkpoint_every, "checkpoint_every"),
            (self.validate_every, "validate_every"),
        ] {
            if v == 0 {
                bail!("training.{k}: must be at least 1");
            }
        }
        Ok(())
    }
}
