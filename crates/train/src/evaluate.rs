//! Registration metrics of a model on a dataset split: what validation, the `train` summary
//! and (per dataset protocol) `eval` report.

use anyhow::Result;
use burn::tensor::Device;
use serde::Serialize;
use superreg_data::{PairDataset, mix_seed};
use superreg_geometry::metrics::pose::{rotation_error_deg, translation_error};
use superreg_geometry::transform::Rigid;
use superreg_model::RegistrationModel;

use crate::config::Config;

/// Seed of evaluation pair `index`: fixed per split, whatever the epoch (the test-time
/// determinism of the reference, which seeds each pair by its index).
pub fn eval_seed(cfg: &Config, index: usize) -> u64 {
    mix_seed(&[cfg.seed, 0xE7A1, index as u64])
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
pub fn score(cfg: &Config, indices: &[usize], est: &[Rigid], gt: &[Rigid]) -> Vec<PairResult> {
    indices
        .iter()
        .zip(est.iter().zip(gt))
        .map(|(&index, (e, g))| {
            let (rre_deg, rte) = (rotation_error_deg(e, g), translation_error(e, g));
            let success = rre_deg < cfg.evaluation.success_rre_deg && rte < cfg.evaluation.success_rte;
            PairResult {
                index,
                rre_deg,
                rte,
                success,
            }
        })
        .collect()
}

/// Registers every pair of `dataset` with `model` (an inference model on `device`), in
/// batches of the training batch size, with the data prepared in the background.
pub fn evaluate(
    cfg: &Config,
    model: &RegistrationModel,
    dataset: &dyn PairDataset,
    overlap_radius: f32,
    device: &Device,
    progress: impl FnMut(usize),
) -> Result<Vec<PairResult>> {
    let records = crate::benchmark::run_pairs(cfg, model, dataset, overlap_radius, device, progress)?;
    Ok(records.iter().map(crate::benchmark::PairRecord::result).collect())
}
