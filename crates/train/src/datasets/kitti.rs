//! KITTI odometry: drives 0-5 train, 6-7 validation, 8-10 test (pairs at least 10 m apart,
//! ICP-refined poses); reported as recall at RRE < 5 deg and RTE < 2 m with the errors over the
//! successes (method-notes §4).

use std::path::PathBuf;

use anyhow::Result;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use superreg_data::PairDataset;
use superreg_data::augment::kitti_protocol;
use superreg_data::kitti::{self, KittiDataset};
use superreg_geometry::metrics::kitti::{kitti_pair, kitti_summary};
use superreg_geometry::transform::Rigid;

use super::{Benchmark, ReportInput, SplitContext, Splits, boxed, opt, radius};

/// `kind = "kitti"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KittiSection {
    /// The folder holding `dataset/sequences` and `dataset/poses`.
    pub root: PathBuf,
    /// Radius of the geometric overlap labels on the voxelized scans (m).
    #[serde(default = "overlap")]
    pub overlap_radius: f64,
    /// Where ICP-refined poses are cached (default `<root>/icp`, Predator's layout).
    pub icp_cache: Option<PathBuf>,
}

fn overlap() -> f64 {
    0.3
}

impl Benchmark for KittiSection {
    fn name(&self) -> &'static str {
        "kitti"
    }

    fn validate(&self) -> Result<()> {
        radius(self.overlap_radius)
    }

    fn splits(&self, _: SplitContext) -> Result<Splits> {
        let icp_cache = self.icp_cache.clone().unwrap_or_else(|| self.root.join("icp"));
        let split = |drives: &[usize], steps| -> Result<Box<dyn PairDataset>> {
            Ok(boxed(KittiDataset {
                root: self.root.clone(),
                pairs: kitti::list_pairs(&self.root, drives)?,
                steps,
                icp_cache: icp_cache.clone(),
            }))
        };
        Ok(Splits {
            train: split(&kitti::TRAIN_DRIVES, kitti_protocol())?,
            val: split(&kitti::VAL_DRIVES, Vec::new())?,
            test: split(&kitti::TEST_DRIVES, Vec::new())?,
            overlap_radius: self.overlap_radius as f32,
            cube_search: false,
        })
    }

    fn report(&self, input: &ReportInput) -> Result<(Value, String)> {
        let pairs: Vec<_> = input
            .records
            .iter()
            .map(|r| kitti_pair(&Rigid::from_rows4(&r.est), &Rigid::from_rows4(&r.gt)))
            .collect();
        let s = kitti_summary(&pairs);
        let line = format!(
            "KITTI: RR {:.1} %, RRE {} deg, RTE {} m (means over successful pairs)\n",
            100.0 * s.recall,
            opt(s.rre_deg),
            opt(s.rte_m)
        );
        let j = json!({"protocol": "kitti", "pairs": s.pairs, "rr": s.recall, "rre_deg": s.rre_deg, "rte_m": s.rte_m});
        Ok((j, line))
    }
}
