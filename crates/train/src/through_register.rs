//! A split's pairs registered as `register` registers a user's pair (the checkpoint's scale
//! rule, orientation search, ICP and confidence) and scored in the model units the pair loop
//! scores in: `eval`'s pipeline figures and the confidence fit at the end of training come from
//! here, so neither rests on another pipeline than the user's.

use anyhow::Result;
use burn::tensor::Device;
use superreg_data::PairDataset;
use superreg_geometry::transform::Rigid;
use superreg_model::RegistrationModel;
use superreg_pipeline::confidence::Evidence;
use superreg_pipeline::prepare::model_frame;
use superreg_pipeline::progress::Progress;
use superreg_pipeline::register::{RegisterOptions, register};

use crate::config::Config;
use crate::score::{PairRecord, PairResult, eval_seed, score};

/// One pair of a split through `register`.
#[derive(Debug, Clone)]
pub struct Registered {
    /// Source into target in the dataset's units: the final estimate and the network's own
    /// before refinement (the identity where `register` refused the pair).
    pub est: Rigid,
    pub network: Rigid,
    /// The ground truth, in the same units.
    pub gt: Rigid,
    pub evidence: Evidence,
    /// `est` and `network` scored by `[evaluation]` in model units.
    pub result: PairResult,
    pub net: PairResult,
    /// Why `register` refused the pair (then scored at the identity, with no evidence).
    pub refused: Option<String>,
}

impl PairRecord {
    /// Takes the pipeline's estimate from `register` (the dataset's units, scored in model
    /// units), keeping the pair loop's result in `pair_loop`.
    pub fn through_register(&mut self, r: &Registered) {
        self.pair_loop = self.result();
        self.est = r.est.to_rows4();
        self.gt = r.gt.to_rows4();
        self.rre_deg = r.result.rre_deg;
        self.rte = r.result.rte;
        self.success = r.result.success;
        self.net = r.net;
    }
}

/// `est` against `gt` (both in the dataset's units) by `cfg`'s success criterion, in the model
/// units its thresholds are in (with the automatic grid the pair's own grid cells, as the
/// loader frames it; else the units as given).
pub fn score_in_model_units(
    cfg: &Config,
    index: usize,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    est: &Rigid,
    gt: &Rigid,
) -> Result<PairResult> {
    let (e, g) = match model_frame(&cfg.pyramid(), src, tgt)? {
        Some(f) => (f.to_model(est), f.to_model(gt)),
        None => (*est, *gt),
    };
    Ok(score(&cfg.evaluation, &[index], &[e], &[g])[0])
}

/// Every pair of `dataset` (as the pair loop draws it: the same per-index seeds) registered by
/// `register` with `opts`, in index order, with a progress bar named `label`.
pub fn register_split(
    cfg: &Config,
    model: &RegistrationModel,
    opts: &RegisterOptions,
    dataset: &dyn PairDataset,
    device: &Device,
    label: &str,
) -> Result<Vec<Registered>> {
    let progress = Progress::new(dataset.len() as u64, label);
    let grid = cfg.model_grid();
    let mut rows = Vec::with_capacity(dataset.len());
    for i in 0..dataset.len() {
        let pair = dataset
            .get(i, eval_seed(cfg.seed, i))
            .map_err(|e| anyhow::anyhow!("pair {i}: {e}"))?;
        let (est, network, evidence, refused) = match register(&grid, model, device, &pair.src, &pair.tgt, opts) {
            Ok(r) => (
                Rigid::from_rows4(&r.transform),
                Rigid::from_rows4(&r.network_transform),
                r.evidence,
                None,
            ),
            Err(e) => {
                tracing::debug!("{label} pair {i}: {e:#}");
                (
                    Rigid::identity(),
                    Rigid::identity(),
                    Evidence::default(),
                    Some(format!("{e:#}")),
                )
            }
        };
        let scored = |pose: &Rigid| score_in_model_units(cfg, i, &pair.src, &pair.tgt, pose, &pair.pose);
        rows.push(Registered {
            result: scored(&est)?,
            net: scored(&network)?,
            est,
            network,
            gt: pair.pose,
            evidence,
            refused,
        });
        progress.inc(1);
    }
    progress.finish_and_clear();
    let refused = rows.iter().filter(|r| r.refused.is_some()).count();
    if refused > 0 {
        tracing::warn!(
            "{label}: register refused {refused} of the {} pairs (scored at the identity; RUST_LOG=debug names each)",
            rows.len()
        );
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With the automatic grid the thresholds are grid cells: a translation error of one input
    /// unit is `1 / unit` cells, and a rotation error is the same in either units.
    #[test]
    fn scores_in_the_grid_cells_of_the_pair() {
        let config = |name: &str| {
            let path = format!("{}/../../configs/{name}.toml", env!("CARGO_MANIFEST_DIR"));
            Config::load_with(std::path::Path::new(&path), &[]).unwrap()
        };
        // The scans config: the automatic grid, success within 2 cells.
        let cfg = config("scans");
        assert_eq!(cfg.evaluation.success_rte, 2.0);
        // A 10 x 10 x 10 block of points 0.1 apart: about 0.1-0.3 input units a cell.
        let cloud: Vec<[f32; 3]> = (0..1000)
            .map(|i| {
                [
                    (i % 10) as f32 * 0.1,
                    ((i / 10) % 10) as f32 * 0.1,
                    (i / 100) as f32 * 0.1,
                ]
            })
            .collect();
        let unit = model_frame(&cfg.pyramid(), &cloud, &cloud).unwrap().unwrap().unit;
        assert!(unit > 0.05 && unit < 1.0, "{unit}");
        let gt = Rigid::identity();
        let off = |d: f64| Rigid::from_translation([d, 0.0, 0.0]);
        let r = score_in_model_units(&cfg, 0, &cloud, &cloud, &off(1.5 * unit), &gt).unwrap();
        assert!((r.rte - 1.5).abs() < 1e-6 && r.success, "{r:?}");
        let r = score_in_model_units(&cfg, 0, &cloud, &cloud, &off(2.5 * unit), &gt).unwrap();
        assert!((r.rte - 2.5).abs() < 1e-6 && !r.success, "{r:?}");
        // Without the automatic grid the units are the dataset's.
        let plain = config("demo");
        assert_eq!(plain.evaluation.success_rte, 0.1);
        let r = score_in_model_units(&plain, 0, &cloud, &cloud, &off(0.05), &gt).unwrap();
        assert!((r.rte - 0.05).abs() < 1e-9 && r.success, "{r:?}");
    }
}
