//! ModelNet40 / ModelLoNet: half1 for training and validation, half2 for testing, under the
//! RPMNet crop protocol; reported with RPMNet's metrics over all pairs and the Chamfer
//! distance against the clean shape (method-notes §4). Relative paths are taken from the
//! working directory.

use std::path::PathBuf;

use anyhow::Result;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use superreg_data::Split;
use superreg_data::modelnet::{self, ModelNetDataset};
use superreg_geometry::metrics::modelnet::{chamfer_distance, modelnet_pair, modelnet_summary};
use superreg_geometry::transform::Rigid;

use super::{Benchmark, ReportInput, SplitContext, Splits, boxed, cache_dir, fraction, opt, p_keep};
use crate::score::eval_seed;

/// `kind = "modelnet"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelNetSection {
    /// The `modelnet40_ply_hdf5_2048` folder (`source = "h5"`) or the `ModelNet40` mesh folder
    /// (`source = "off"`).
    pub root: PathBuf,
    #[serde(default)]
    pub source: ModelNetSource,
    /// Crop keep ratio for training and validation.
    #[serde(default = "p_keep")]
    pub p_keep: f64,
    /// Crop keep ratio of the test split (0.5 is ModelLoNet); `p_keep` when left out.
    pub test_p_keep: Option<f64>,
    /// Where sampled meshes are cached (default `<root>/superreg-cache`).
    pub cache_dir: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelNetSource {
    #[default]
    H5,
    Off,
}

impl Benchmark for ModelNetSection {
    fn name(&self) -> &'static str {
        "modelnet"
    }

    fn validate(&self) -> Result<()> {
        fraction(self.p_keep, "p_keep")?;
        self.test_p_keep.map_or(Ok(()), |p| fraction(p, "test_p_keep"))
    }

    fn splits(&self, _: SplitContext) -> Result<Splits> {
        let cache = cache_dir(&self.root, &self.cache_dir).join("off-2048");
        let read = |split| match self.source {
            ModelNetSource::H5 => modelnet::read_h5_release(&self.root, split),
            ModelNetSource::Off => modelnet::read_off_release(&self.root, split, &cache),
        };
        Ok(Splits {
            train: boxed(ModelNetDataset::new(read(Split::Train)?, self.p_keep)),
            val: boxed(ModelNetDataset::new(read(Split::Val)?, self.p_keep)),
            test: boxed(ModelNetDataset::new(
                read(Split::Test)?,
                self.test_p_keep.unwrap_or(self.p_keep),
            )),
            overlap_radius: 0.04,
            cube_search: false,
        })
    }

    fn report(&self, input: &ReportInput) -> Result<(Value, String)> {
        report(input)
    }

    fn object_scale(&self) -> bool {
        true
    }
}

/// The ModelNet protocol (also the demo's): errors over all pairs, and the Chamfer distance
/// against the clean shape (each pair is rebuilt from its seed for its clouds).
pub fn report(input: &ReportInput) -> Result<(Value, String)> {
    let mut pairs = Vec::with_capacity(input.records.len());
    for r in input.records {
        let (est, gt) = (Rigid::from_rows4(&r.est), Rigid::from_rows4(&r.gt));
        let mut m = modelnet_pair(&est, &gt);
        let s = input
            .dataset
            .get(r.index, eval_seed(input.ctx.seed, r.index))
            .map_err(anyhow::Error::msg)?;
        m.chamfer = s
            .raw
            .as_ref()
            .map(|raw| chamfer_distance(&s.src, &s.tgt, raw, &est, &gt));
        pairs.push(m);
    }
    Ok(summary_report(&pairs, "ModelNet protocol"))
}

/// RPMNet's errors over all pairs, without the Chamfer distance (pairs with no clean shape).
pub fn errors_report(input: &ReportInput) -> (Value, String) {
    let pairs: Vec<_> = input
        .records
        .iter()
        .map(|r| modelnet_pair(&Rigid::from_rows4(&r.est), &Rigid::from_rows4(&r.gt)))
        .collect();
    summary_report(&pairs, "errors")
}

fn summary_report(pairs: &[superreg_geometry::metrics::modelnet::ModelNetPair], title: &str) -> (Value, String) {
    let s = modelnet_summary(pairs);
    let line = format!(
        "{title}: RRE {:.3} deg, RTE {:.4}, CD {} (means over all pairs)\n",
        s.err_r_deg_mean,
        s.err_t_mean,
        opt(s.chamfer_dist)
    );
    let j = json!({
        "protocol": "modelnet", "pairs": s.pairs, "rre_deg_mean": s.err_r_deg_mean,
        "rre_deg_rmse": s.err_r_deg_rmse, "rte_mean": s.err_t_mean, "rte_rmse": s.err_t_rmse,
        "euler_r_rmse": s.r_rmse, "euler_r_mae": s.r_mae, "t_rmse": s.t_rmse, "t_mae": s.t_mae,
        "chamfer_distance": s.chamfer_dist,
    });
    (j, line)
}
