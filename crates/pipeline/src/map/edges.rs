//! The map's registrations: every candidate pair as `register` does it. Where the checkpoint's
//! scale rule frames each cloud on its own (the automatic grid, with one unit for the whole
//! folder; metric clouds as given), each scan is prepared once (its grid, turns, pyramids and
//! backbone features, [`crate::features`]) and serves every pair it is in; the object rules
//! frame each pair by both its clouds, so there each pair is registered from the start.

use anyhow::{Result, anyhow, bail};
use burn::tensor::Device;
use superreg_geometry::scale::{PairFrame, auto_voxel};
use superreg_geometry::transform::Rigid;
use superreg_model::RegistrationModel;

use super::partners::{overlap_score, partner_pairs};
use super::{EdgeReport, EdgeStatus, MapOptions, Plan};
use crate::features::{PreparedCloud, prepare_cloud};
use crate::frame::ScaleRule;
use crate::prepare::ModelGrid;
use crate::progress::Progress;
use crate::register::{Framing, RegisterOptions, Registration, register, register_prepared, turns};

/// The frame every scan of a map shares: one unit (input units a model unit), each scan
/// centred on its centroid or taken as it is.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SharedFrame {
    pub unit: f64,
    pub centred: bool,
}

/// The frame the scans share under `opts`: with the automatic grid, the geometric mean of
/// the scans' own automatic grids (or `--voxel`), each scan centred; metric clouds as given.
/// `None` under the object rules, which frame each pair by both its clouds.
pub fn shared_frame(scans: &[(&str, &[[f32; 3]])], opts: &RegisterOptions) -> Result<Option<SharedFrame>> {
    Ok(match opts.scale {
        ScaleRule::Auto { points } => {
            let unit = match opts.voxel {
                Some(v) => v,
                // A scan without a grid of its own fails its pairs when it is prepared.
                None => {
                    let logs: Vec<f64> = scans
                        .iter()
                        .filter_map(|s| auto_voxel(s.1, points))
                        .map(f64::ln)
                        .collect();
                    if logs.is_empty() {
                        bail!("no scan has two distinct finite points");
                    }
                    (logs.iter().sum::<f64>() / logs.len() as f64).exp()
                }
            };
            Some(SharedFrame { unit, centred: true })
        }
        ScaleRule::AsGiven => Some(SharedFrame {
            unit: 1.0,
            centred: false,
        }),
        ScaleRule::Spacing { .. } | ScaleRule::Extent => None,
    })
}

/// A scan's centre (input units) and its preparation, or why it failed.
type PreparedScan = ([f64; 3], Result<PreparedCloud, String>);

/// The scans prepared once each, on demand, and let go once no later pair needs them.
struct Prepared<'a> {
    grid: &'a ModelGrid,
    model: &'a RegistrationModel,
    device: &'a Device,
    scans: &'a [(&'a str, &'a [[f32; 3]])],
    opts: &'a RegisterOptions,
    shared: SharedFrame,
    turns: Vec<Rigid>,
    done: Vec<Option<PreparedScan>>,
}

impl Prepared<'_> {
    /// The `k`-th scan's centre and preparation.
    fn get(&mut self, k: usize) -> &PreparedScan {
        if self.done[k].is_none() {
            let (name, points) = self.scans[k];
            let centre = if self.shared.centred {
                PairFrame::with_unit(points, points, self.shared.unit).src_centre
            } else {
                [0.0; 3]
            };
            let framing = self.framing(centre, centre);
            let how = framing.preparation(name, &self.turns, self.opts, self.grid);
            let prepared = prepare_cloud(self.grid, self.model, self.device, framing.frame.src(points), &how);
            self.done[k] = Some((centre, prepared.map_err(|e| format!("{e:#}"))));
        }
        self.done[k].as_ref().expect("prepared above")
    }

    /// The framing of a pair of scans centred at `a` and `b`.
    fn framing(&self, a: [f64; 3], b: [f64; 3]) -> Framing {
        let unit = self.shared.unit;
        Framing {
            init: Rigid::identity(),
            frame: PairFrame {
                src_centre: a,
                tgt_centre: b,
                unit,
            },
            voxel: Framing::first_grid(self.grid, self.opts, unit),
            check_density: !self.shared.centred,
            seconds: 0.0,
        }
    }

    /// The network's overlap score of scans `i` and `j` (`None` when either failed to
    /// prepare): the transformer and heads only, from their features.
    fn score(&mut self, i: usize, j: usize) -> Option<f64> {
        self.get(i);
        self.get(j);
        let (Some((_, Ok(a))), Some((_, Ok(b)))) = (&self.done[i], &self.done[j]) else {
            return None;
        };
        let n = a.turns.len();
        let out = self
            .model
            .match_features(&a.features, &b.features.select(&vec![0; n]), None);
        Some(overlap_score(&out, n))
    }

    /// Scan `i` onto scan `j` from their preparations.
    fn register(&mut self, i: usize, j: usize) -> Result<Registration> {
        // Pairs come in order of their first scan: the scans before it are done with.
        for k in 0..i {
            self.done[k] = None;
        }
        let a = self.get(i).0;
        let b = self.get(j).0;
        let framing = self.framing(a, b);
        let (Some((_, src)), Some((_, tgt))) = (&self.done[i], &self.done[j]) else {
            unreachable!("both prepared above")
        };
        let (src, tgt) = (
            src.as_ref().map_err(|e| anyhow!("{e}"))?,
            tgt.as_ref().map_err(|e| anyhow!("{e}"))?,
        );
        register_prepared(self.grid, self.model, src, tgt, &framing, self.opts)
    }
}

/// Registers every candidate pair (`pairs` in order of their first scan), in parallel with
/// nothing (the model's kernels use the cores).
pub(super) fn register_edges(
    grid: &ModelGrid,
    model: &RegistrationModel,
    device: &Device,
    scans: &[(&str, &[[f32; 3]])],
    plan: Plan,
    opts: &MapOptions,
) -> Result<(Vec<EdgeReport>, Option<SharedFrame>)> {
    let shared = shared_frame(scans, &opts.register)?;
    match shared {
        Some(f) => tracing::info!(
            "every scan prepared once, in one frame: {} input units a model unit",
            f.unit
        ),
        None => tracing::info!(
            "this checkpoint's scale rule ({}) frames each pair by both its clouds: each pair is prepared on its own",
            opts.register.scale.name()
        ),
    }
    let mut prepared = shared.map(|shared| Prepared {
        grid,
        model,
        device,
        scans,
        opts: &opts.register,
        shared,
        turns: turns(&opts.register),
        done: scans.iter().map(|_| None).collect(),
    });
    let pairs = match (plan, prepared.as_mut()) {
        (Plan::Pairs(p), _) => p,
        (Plan::Partners(k), Some(p)) => partner_pairs(scans.len(), k, |i, j| p.score(i, j)),
        (Plan::Partners(_), None) => bail!(
            "{} scans: past --all-pairs-up-to an unordered folder is paired by the network's overlap score, which needs scans framed on their own; this checkpoint's scale rule ({}) frames each pair by both its clouds: pass --sequential for an ordered sequence, or raise --all-pairs-up-to",
            scans.len(),
            opts.register.scale.name()
        ),
    };
    let progress = Progress::new(pairs.len() as u64, "map");
    let mut kept = 0;
    let edges = pairs
        .iter()
        .map(|&(i, j, odometry)| {
            let r = match prepared.as_mut() {
                Some(p) => p.register(i, j),
                None => register(grid, model, device, scans[i].1, scans[j].1, &opts.register),
            };
            progress.inc(1);
            let report = edge_report(i, j, odometry, r, scans);
            kept += (report.likely_wrong == Some(false)) as usize;
            progress.set_message(format!("{kept} confident"));
            report
        })
        .collect();
    progress.finish_and_clear();
    Ok((edges, shared))
}

/// What became of pair `i` -> `j`: its registration, or why it failed.
fn edge_report(
    i: usize,
    j: usize,
    odometry: bool,
    r: Result<Registration>,
    scans: &[(&str, &[[f32; 3]])],
) -> EdgeReport {
    match r {
        Ok(r) => EdgeReport {
            from: i,
            to: j,
            odometry,
            status: EdgeStatus::Kept,
            likely_wrong: Some(r.likely_wrong),
            transform: Some(r.transform),
            confidence: Some(r.confidence),
            line: None,
            residual_deg: None,
            residual_translation: None,
            error: None,
        },
        Err(e) => EdgeReport {
            from: i,
            to: j,
            odometry,
            status: EdgeStatus::Failed,
            transform: None,
            confidence: None,
            likely_wrong: None,
            line: None,
            residual_deg: None,
            residual_translation: None,
            error: Some(format!("{} -> {}: {e:#}", scans[i].0, scans[j].0)),
        },
    }
}
