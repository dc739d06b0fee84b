//! Scoring, the bottom layer of evaluation: the errors and success of an estimate, the record
//! of one registered pair, and their summaries. The pair loop (`pair_loop`) fills the records;
//! the datasets' protocol reports (`datasets`) read them; neither is imported here.

use serde::{Deserialize, Serialize};
use superreg_data::mix_seed;
use superreg_geometry::metrics::pose::{rotation_error_deg, translation_error};
use superreg_geometry::transform::Rigid;

/// Seed of evaluation pair `index` for the config seed `seed`: fixed per split, whatever the
/// epoch (the test-time determinism of the reference, which seeds each pair by its index).
pub fn eval_seed(seed: u64, index: usize) -> u64 {
    mix_seed(&[seed, 0xE7A1, index as u64])
}

/// The success criterion of validation, of the `train` summary and of `eval` (`[evaluation]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvaluationSection {
    pub success_rre_deg: f64,
    pub success_rte: f64,
}

impl Default for EvaluationSection {
    fn default() -> Self {
        Self {
            success_rre_deg: 10.0,
            success_rte: 0.1,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PairResult {
    pub index: usize,
    pub rre_deg: f64,
    pub rte: f64,
    pub success: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    pub pairs: usize,
    pub success_rate: f64,
    pub rre_mean: f64,
    pub rte_mean: f64,
}

/// The summary of a split (the config's whole pipeline), with `[register] refine` the
/// network's own estimates' too, and always the network alone with the paper's inference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Scores {
    /// The network alone as the paper infers: the top `matcher.top_k_fraction` of its
    /// correspondences by weight into the weighted Kabsch, nothing after it.
    pub network_top_k: Summary,
    #[serde(flatten)]
    pub summary: Summary,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub network: Option<Summary>,
}

impl Scores {
    /// Of `records`; `refined` when a refinement followed the network.
    pub fn of(records: &[PairRecord], refined: bool) -> Scores {
        let results: Vec<PairResult> = records.iter().map(PairRecord::result).collect();
        let network: Vec<PairResult> = records.iter().map(|r| r.net).collect();
        let top_k: Vec<PairResult> = records.iter().map(|r| r.top_k).collect();
        Scores {
            summary: summarise(&results),
            network: refined.then(|| summarise(&network)),
            network_top_k: summarise(&top_k),
        }
    }

    /// One line leading with the network alone, the pipeline beside it.
    pub fn line(&self) -> String {
        let t = &self.network_top_k;
        let mut out = format!(
            "the network alone (top-k weighted Kabsch) {:.1} % (RRE {:.2} deg); the pipeline {:.1} % (RRE {:.2} deg, RTE {:.4})",
            100.0 * t.success_rate,
            t.rre_mean,
            100.0 * self.summary.success_rate,
            self.summary.rre_mean,
            self.summary.rte_mean
        );
        if let Some(n) = self.network {
            out += &format!(", its network's estimate before ICP {:.1} %", 100.0 * n.success_rate);
        }
        out
    }
}

pub fn summarise(results: &[PairResult]) -> Summary {
    let n = results.len().max(1) as f64;
    Summary {
        pairs: results.len(),
        success_rate: results.iter().filter(|r| r.success).count() as f64 / n,
        rre_mean: results.iter().map(|r| r.rre_deg).sum::<f64>() / n,
        rte_mean: results.iter().map(|r| r.rte).sum::<f64>() / n,
    }
}

/// RRE (degrees), RTE and success of estimated against ground-truth poses.
pub fn score(success: &EvaluationSection, indices: &[usize], est: &[Rigid], gt: &[Rigid]) -> Vec<PairResult> {
    indices
        .iter()
        .zip(est.iter().zip(gt))
        .map(|(&index, (e, g))| {
            let (rre_deg, rte) = (rotation_error_deg(e, g), translation_error(e, g));
            PairResult {
                index,
                rre_deg,
                rte,
                success: rre_deg < success.success_rre_deg && rte < success.success_rte,
            }
        })
        .collect()
}

/// Seconds per pair in each stage (a batch's time split evenly over its pairs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PairTimes {
    pub preprocess: f64,
    pub backbone: f64,
    pub transformer: f64,
    /// Correlation, correspondences and the outlier filter.
    pub matching: f64,
    /// The weighted Kabsch (or RANSAC) solve.
    pub solve: f64,
    /// ICP from the network's estimate (`[register] refine = "icp"`), 0 without.
    pub refine: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairRecord {
    pub index: usize,
    pub est: [[f64; 4]; 4],
    pub gt: [[f64; 4]; 4],
    pub rre_deg: f64,
    pub rte: f64,
    pub success: bool,
    /// The network's own estimate scored before any refinement (the same as above without
    /// `[register] refine`).
    pub net: PairResult,
    /// The network alone with the paper's inference (see [`Scores::network_top_k`]).
    pub top_k: PairResult,
    /// The pair loop's own pipeline (the pair as the loader gives it, no orientation search):
    /// the same as above unless `eval` took the pipeline's result from `register`.
    pub pair_loop: PairResult,
    /// Correspondences used for the pose, their mean weight and their inlier ratio at
    /// `INLIER_DISTANCE` under the ground truth.
    pub kept: usize,
    pub mean_weight: f64,
    pub inlier_ratio: f64,
    /// Mean soft overlap label of the source superpoints (the overlap ratio of the pair).
    pub overlap: f64,
    pub times: PairTimes,
    /// Weight of every correspondence and whether it is an inlier (within the InfoNCE
    /// positive radius under the ground truth): the weight histogram's data.
    #[serde(skip)]
    pub weights: Vec<(f32, bool)>,
}

impl PairRecord {
    pub fn result(&self) -> PairResult {
        PairResult {
            index: self.index,
            rre_deg: self.rre_deg,
            rte: self.rte,
            success: self.success,
        }
    }
}
