//! The embedded demo: procedural shapes under the ModelNet protocol, scored like ModelNet.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use superreg_data::Split;
use superreg_data::demo::DemoDataset;

use super::{Benchmark, ReportInput, SplitContext, Splits, boxed, fraction, p_keep};

/// `kind = "demo"`: no download.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoSection {
    pub train_shapes: usize,
    pub val_shapes: usize,
    pub test_shapes: usize,
    /// Fraction of each cloud kept by the half-space crop (0.7 ModelNet, 0.5 ModelLoNet).
    #[serde(default = "p_keep")]
    pub p_keep: f64,
}

impl Benchmark for DemoSection {
    fn name(&self) -> &'static str {
        "demo"
    }

    fn validate(&self) -> Result<()> {
        for (v, k) in [
            (self.train_shapes, "train_shapes"),
            (self.val_shapes, "val_shapes"),
            (self.test_shapes, "test_shapes"),
        ] {
            if v == 0 {
                bail!("dataset.{k}: must be at least 1");
            }
        }
        fraction(self.p_keep, "p_keep")
    }

    fn splits(&self, ctx: SplitContext) -> Result<Splits> {
        let make = |split, n| boxed(DemoDataset::new(split, n, ctx.seed, self.p_keep));
        Ok(Splits {
            train: make(Split::Train, self.train_shapes),
            val: make(Split::Val, self.val_shapes),
            test: make(Split::Test, self.test_shapes),
            overlap_radius: 0.04,
            cube_search: false,
        })
    }

    fn report(&self, input: &ReportInput) -> Result<(Value, String)> {
        super::modelnet::report(input)
    }

    fn object_scale(&self) -> bool {
        true
    }
}
