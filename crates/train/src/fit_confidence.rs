//! The end of a training run: its checkpoint's own confidence. The run's validation pairs are
//! registered as `register` registers a user's pair (the checkpoint's scale rule, orientation
//! search and ICP), the logistic model of their evidence is fit on them
//! ([`superreg_pipeline::calibration::fit`]) and stored in `best.ckpt`; the test pairs, which neither the
//! fit nor the checkpoint's choice has seen, are registered the same way to judge it.

use std::path::Path;

use anyhow::Result;
use burn::tensor::Device;
use serde::Serialize;
use superreg_data::PairDataset;
use superreg_pipeline::calibration::{Calibration, Judged, fit, judge};
use superreg_pipeline::confidence::Evidence;
use superreg_pipeline::register::RegisterOptions;

use crate::checkpoint;
use crate::score::{PairResult, Summary, summarise};
use crate::through_register::register_split;

/// The fit a run ended with and how it did on the test split.
#[derive(Debug, Clone, Serialize)]
pub struct ConfidenceReport {
    /// The checkpoint's own fit; `None`: no validation pairs, and the global fit stays.
    pub fit: Option<Calibration>,
    /// The confidences of the test pairs under the fit in use.
    pub test: Judged,
    /// The test pairs as `register` registers a user's pair (its scale rule, orientation
    /// search and ICP), which the training's own pair loop does not all do.
    pub register: Summary,
}

/// Fits the confidence of the checkpoint at `path` on `val`, stores it there, and judges it on
/// `test`.
pub fn fit_and_judge(
    path: &Path,
    val: &dyn PairDataset,
    test: &dyn PairDataset,
    device: &Device,
) -> Result<ConfidenceReport> {
    let ck = checkpoint::load(path, device)?;
    let opts = RegisterOptions {
        calibration: Calibration::global(),
        ..ck.register_options()
    };
    let rows: Vec<(Evidence, bool)> = register_split(&ck.config, &ck.model, &opts, val, device, "confidence")?
        .into_iter()
        .map(|r| (r.evidence, r.result.success))
        .collect();
    let right = rows.iter().filter(|r| r.1).count();
    let fitted = fit(
        &rows,
        format!("{} validation pairs of the run ({right} right)", rows.len()),
    );
    match &fitted {
        Some(cal) => checkpoint::set_calibration(path, cal)?,
        None => tracing::warn!(
            "confidence: {right} of the {} validation pairs registered right, too one-sided to fit on; the checkpoint keeps the global fit",
            rows.len()
        ),
    }
    let cal = fitted.clone().unwrap_or_else(Calibration::global);
    let opts = RegisterOptions {
        calibration: cal.clone(),
        ..opts
    };
    let test_rows = register_split(&ck.config, &ck.model, &opts, test, device, "test")?;
    let p: Vec<f64> = test_rows.iter().map(|r| cal.probability(&r.evidence)).collect();
    let right: Vec<bool> = test_rows.iter().map(|r| r.result.success).collect();
    let results: Vec<PairResult> = test_rows.iter().map(|r| r.result).collect();
    Ok(ConfidenceReport {
        fit: fitted,
        test: judge(&p, &right, cal.likely_wrong_below),
        register: summarise(&results),
    })
}
