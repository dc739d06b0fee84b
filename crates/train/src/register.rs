//! `register`: one pair of the user's clouds through a checkpoint. The pair is first put in the
//! frame the checkpoint's model was trained in ([`ScaleRule`]: grid cells for the automatic
//! grid, the training spacing for object-scale models, the clouds as given for metric ones),
//! resampled to the checkpoint's density, capped in superpoints so a huge cloud cannot exhaust
//! memory, registered, optionally refined by ICP, and the transform mapped back to the input
//! units.

use std::time::Instant;

use anyhow::{Result, bail};
use burn::tensor::Device;
use serde::Serialize;
use superreg_geometry::neighbors::median_spacing;
use superreg_geometry::scale::PairFrame;
use superreg_geometry::transform::{Rigid, cube_rotations};
use superreg_geometry::voxel::voxel_subsample;
use superreg_model::RegistrationModel;
use superreg_model::model::StageTimes;
use superreg_model::output::ModelOutput;

use crate::calibration::Calibration;
use crate::checkpoint::TrainedOn;
use crate::confidence::{Evidence, agreeing, surface_fit};
use crate::config::{Config, Refine};
use crate::inspect::density_hint;
use crate::loader::DataScale;
use crate::orientation::{Hypothesis, best_of, verdicts};
use crate::pipeline::{batch, pyramids};
use crate::refine::{ICP_ITERATIONS, IcpPlan, refine};

/// How a pair is mapped into the model's units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScaleRule {
    /// The clouds as given (metric checkpoints: 3DMatch, KITTI, or `--scale none`).
    AsGiven,
    /// The checkpoint's automatic grid: each cloud centred, one unit from both clouds' own
    /// grids ([`PairFrame::auto`]).
    Auto { points: usize },
    /// Object-scale checkpoints (demo, ModelNet: fixed-size samples in the unit sphere): each
    /// cloud thinned to the training point count if larger; a pair whose median spacing is
    /// within [`KEEP_SCALE`] of the training clouds' ([`DataScale`]) is taken at its scale,
    /// another scaled to that spacing; both clouds are moved by one vector, the target's
    /// bounding-box centre, unless their centres are further apart than [`MAX_OFFSET`]. A crop
    /// or a translation of the pair moves neither the scale nor the relative pose.
    Spacing { spacing: f64, points: usize },
    /// The former object rule, kept to compare with: one centre and scale for both clouds,
    /// their joint centroid and the largest distance from it (as the ModelNet release
    /// normalises a whole shape; a crop or a translation between the clouds changes it).
    Extent,
}

impl ScaleRule {
    /// The rule a checkpoint trained with `cfg` at `scale` calls for.
    pub fn for_checkpoint(cfg: &Config, scale: Option<&DataScale>) -> ScaleRule {
        if let Some(points) = cfg.preprocessing.auto_points() {
            return ScaleRule::Auto { points };
        }
        if !cfg.object_scale() {
            return ScaleRule::AsGiven;
        }
        match scale {
            Some(s) if s.spacing > 0.0 => ScaleRule::Spacing {
                spacing: s.spacing,
                points: s.points,
            },
            // A checkpoint from before the scale was recorded.
            _ => ScaleRule::Extent,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            ScaleRule::AsGiven => "none",
            ScaleRule::Auto { .. } => "auto",
            ScaleRule::Spacing { .. } => "spacing",
            ScaleRule::Extent => "extent",
        }
    }
}

/// Options of one registration.
#[derive(Debug, Clone)]
pub struct RegisterOptions {
    /// Resample both clouds on this grid first, in input units (with the automatic grid: the
    /// size of one grid cell, instead of the clouds' own).
    pub voxel: Option<f64>,
    /// How the network's estimate is refined (`[register] refine`; ICP: see
    /// [`crate::refine::refine`]); with a refinement, a checkpoint trained for it searches the
    /// cube's 24 orientations by ICP's verdicts.
    pub refine: Refine,
    /// ICP's first-stage correspondence distance in input units (the second stage takes a
    /// quarter of it); `None`: two grid cells.
    pub icp_threshold: Option<f64>,
    /// ICP's iterations at most, a stage.
    pub icp_iterations: usize,
    /// A guess of the transform (source into target, input units): the source is moved by it
    /// first, and the result includes it.
    pub init: Option<Rigid>,
    /// Refuse clouds with more superpoints than this.
    pub max_superpoints: usize,
    pub scale: ScaleRule,
    /// Try the source in the cube's 24 rotations (checkpoints trained with `rotation = "any"`).
    pub cube_search: bool,
    /// How much the network's vote counts in the orientation search, 0 to 1 (see
    /// [`crate::orientation::verdicts`]): the checkpoint's own held-out success before ICP
    /// where it records one, else 1.
    pub vote: f64,
    /// The median spacing of the training clouds in model units, when the checkpoint records
    /// it (density warnings compare with it).
    pub training_spacing: Option<f64>,
    /// The confidence's fit: the checkpoint's own, else the global one.
    pub calibration: Calibration,
}

impl RegisterOptions {
    /// What `register` does with a checkpoint unless told otherwise: its own scale rule, its
    /// config's `[register] refine`, the cube search it was trained for, ICP's defaults.
    pub fn for_checkpoint(ck: &crate::checkpoint::Checkpoint) -> RegisterOptions {
        RegisterOptions {
            calibration: ck.header.calibration.clone().unwrap_or_else(Calibration::global),
            ..RegisterOptions::for_model(
                &ck.config,
                ck.header.trained_on.as_ref(),
                ck.header.position.best_network_success,
            )
        }
    }

    /// The same for a model still in training: `cfg` and what it is `trained_on`, `vote` its
    /// network's own held-out success before ICP (`None`: the vote counts fully); the global
    /// confidence fit.
    pub fn for_model(cfg: &Config, trained_on: Option<&TrainedOn>, vote: Option<f64>) -> RegisterOptions {
        RegisterOptions {
            voxel: None,
            refine: cfg.register.refine,
            icp_threshold: None,
            icp_iterations: ICP_ITERATIONS,
            init: None,
            max_superpoints: 5000,
            scale: ScaleRule::for_checkpoint(cfg, trained_on.map(|t| &t.scale)),
            cube_search: trained_on.is_some_and(|t| t.cube_search),
            vote: vote.unwrap_or(1.0).clamp(0.0, 1.0),
            training_spacing: trained_on.map(|t| t.scale.spacing),
            calibration: Calibration::global(),
        }
    }
}

/// How the pair was put in model units: `x -> (x - centre) / unit`, per cloud.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameReport {
    pub rule: &'static str,
    pub src_centre: [f64; 3],
    pub tgt_centre: [f64; 3],
    /// Input units per model unit (with the automatic grid: the size of a grid cell).
    pub unit: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct RegisterTimes {
    pub preprocess: f64,
    pub backbone: f64,
    pub transformer: f64,
    pub matching: f64,
    pub solve: f64,
    pub refine: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Registration {
    /// Source into target, row-major 4x4.
    pub transform: [[f64; 4]; 4],
    /// The network's estimate before any refinement.
    pub network_transform: [[f64; 4]; 4],
    pub superpoints: [usize; 2],
    pub correspondences: usize,
    /// Correspondences (of all, one a superpoint) the network's estimate maps within
    /// `matcher.ransac_threshold` of their partner.
    pub inliers: usize,
    /// Orientations of the source tried (24 for a checkpoint trained on the cube's cell).
    pub hypotheses: usize,
    pub mean_weight: f64,
    /// Mean predicted overlap probability of the source and target superpoints.
    pub predicted_overlap: [f64; 2],
    /// How far the result can be trusted, 0 to 1 ([`crate::confidence`]).
    pub confidence: f64,
    /// The confidence is below the calibration's `likely_wrong_below`.
    pub likely_wrong: bool,
    /// The figures behind the confidence, for the final transform.
    pub evidence: Evidence,
    /// ICP's fitness: the share of the source within ICP's own last correspondence distance.
    pub icp_fitness: Option<f64>,
    /// The frame the clouds were registered in.
    pub frame: FrameReport,
    pub warnings: Vec<String>,
    pub times: RegisterTimes,
    /// The kept correspondences' source superpoints (source frame) and weights.
    #[serde(skip)]
    pub kept_points: Vec<([f32; 3], f32)>,
    /// Their partners, the target superpoints (target frame), in the same order.
    #[serde(skip)]
    pub kept_targets: Vec<[f32; 3]>,
}

/// Warnings when a cloud's density (model units) is off the checkpoint's, with every figure
/// and the `--voxel` that fits in input units (`unit` of them a model unit). A checkpoint
/// trained on clouds as they come (`voxelize_input = false`: the demo's and ModelNet's fixed
/// point counts) is judged by its training spacing, one that voxelizes by its grid `dl`.
fn density_warnings(name: &str, points: &[[f32; 3]], dl: f64, training_spacing: Option<f64>, unit: f64) -> Vec<String> {
    let Some(spacing) = median_spacing(points, 50_000) else {
        return Vec::new();
    };
    if let Some(ts) = training_spacing.filter(|v| *v > 0.0) {
        let (sp, ts) = (spacing * unit, ts * unit);
        return if spacing * unit < 0.5 * ts {
            vec![format!(
                "{name}: denser than the checkpoint's training clouds (spacing {sp:.4} vs {ts:.4}); resample it (--voxel {ts:.4})"
            )]
        } else if sp > 2.0 * ts {
            vec![format!(
                "{name}: much sparser than the checkpoint's training clouds (spacing {sp:.4} vs {ts:.4}); expect a poor estimate"
            )]
        } else {
            Vec::new()
        };
    }
    let kept = voxel_subsample(points, dl as f32).len() as f64 / points.len().max(1) as f64;
    let (suggest, hint) = density_hint(spacing, kept, dl, unit);
    match suggest {
        Some(v) => vec![format!("{name}: {hint} (--voxel {v:.4})")],
        None if spacing > 2.0 * dl => vec![format!("{name}: {hint}")],
        None => Vec::new(),
    }
}

/// Every `len / points`-th point (the first `points` of a regular stride), or all of them.
fn thin(cloud: &[[f32; 3]], points: usize) -> Vec<[f32; 3]> {
    if cloud.len() <= points || points == 0 {
        return cloud.to_vec();
    }
    (0..points).map(|i| cloud[i * cloud.len() / points]).collect()
}

/// The joint centroid of two clouds and the largest distance from it.
fn extent_frame(src: &[[f32; 3]], tgt: &[[f32; 3]]) -> PairFrame {
    let all = || src.iter().chain(tgt);
    let n = (src.len() + tgt.len()).max(1) as f64;
    let centre: [f64; 3] = std::array::from_fn(|k| all().map(|p| p[k] as f64).sum::<f64>() / n);
    let scale = all()
        .map(|p| (0..3).map(|k| (p[k] as f64 - centre[k]).powi(2)).sum::<f64>().sqrt())
        .fold(0.0, f64::max);
    PairFrame {
        src_centre: centre,
        tgt_centre: centre,
        unit: if scale > 0.0 { scale } else { 1.0 },
    }
}

type Cloud = Vec<[f32; 3]>;

/// The spacing ratios (the pair's to the training clouds') that [`ScaleRule::Spacing`] takes
/// as the training scale. Measured with a demo checkpoint on 100 ModelNet-protocol pairs of
/// the real meshes, each pair scaled by a factor (BENCHMARKS.md, "The scale rule of object
/// checkpoints", has the rules side by side): pairs in the unit sphere come at
/// 0.65-1.11 and register best as they are; scaled by 0.7 (ratio ~0.56) still better as given
/// (57 against 51 pairs), by 0.5 or 2 (~0.4, ~1.6) better scaled (51 against 30 and 40).
pub const KEEP_SCALE: (f64, f64) = (0.5, std::f64::consts::SQRT_2);

/// Model units between the two clouds' bounding-box centres beyond which
/// [`ScaleRule::Spacing`] brings the source's onto the target's: the object protocols move the
/// source by at most 0.5 a coordinate (0.87) and their crops move the centres by a little more
/// (at most 0.97 over 200 pairs), so a pair further apart than the unit sphere's radius is no
/// pose the model has seen.
pub const MAX_OFFSET: f64 = 1.0;

/// The centre of a cloud's axis-aligned bounding box (finite points).
fn box_centre(points: &[[f32; 3]]) -> [f64; 3] {
    superreg_geometry::cloud::Bounds::of(points).map_or([0.0; 3], |b| b.centre())
}

/// The frame of a pair under `rule` (`voxel` in input units overrides the automatic grid), and
/// the clouds to register in it (thinned for [`ScaleRule::Spacing`]).
fn frame(rule: ScaleRule, src: &[[f32; 3]], tgt: &[[f32; 3]], voxel: Option<f64>) -> Result<(PairFrame, Cloud, Cloud)> {
    let origin = PairFrame {
        src_centre: [0.0; 3],
        tgt_centre: [0.0; 3],
        unit: 1.0,
    };
    Ok(match rule {
        ScaleRule::AsGiven => (origin, src.to_vec(), tgt.to_vec()),
        ScaleRule::Auto { points } => {
            let f = match voxel {
                Some(v) => PairFrame::with_unit(src, tgt, v),
                None => PairFrame::auto(src, tgt, points).map_err(anyhow::Error::msg)?,
            };
            (f, src.to_vec(), tgt.to_vec())
        }
        ScaleRule::Spacing { spacing, points } => {
            let (s, t) = (thin(src, points), thin(tgt, points));
            let sp = |c: &[[f32; 3]], which: &str| {
                median_spacing(c, 50_000)
                    .filter(|v| *v > 0.0)
                    .ok_or_else(|| anyhow::anyhow!("the {which} cloud has no two distinct points"))
            };
            let ratio = (sp(&s, "source")? * sp(&t, "target")?).sqrt() / spacing;
            let unit = if (KEEP_SCALE.0..=KEEP_SCALE.1).contains(&ratio) {
                1.0
            } else {
                ratio
            };
            let (bs, bt) = (box_centre(&s), box_centre(&t));
            let apart = (0..3).map(|k| (bs[k] - bt[k]).powi(2)).sum::<f64>().sqrt() / unit;
            let frame = PairFrame {
                src_centre: if apart > MAX_OFFSET { bs } else { bt },
                tgt_centre: bt,
                unit,
            };
            (frame, s, t)
        }
        ScaleRule::Extent => (extent_frame(src, tgt), src.to_vec(), tgt.to_vec()),
    })
}

/// Kept correspondences below which their agreement with the pose checks nothing: twice the
/// three that determine it.
pub const MIN_EVIDENCE: usize = 6;

/// Superpoints a cloud needs: the three correspondences a pose rests on.
pub const MIN_SUPERPOINTS: usize = 3;

/// Coordinates beyond which f32 arithmetic fails: squared distances overflow past 1.8e19, and
/// differences of coordinates double them.
pub const MAX_COORDINATE: f64 = 1e18;

/// Refuses a cloud whose coordinates the computation cannot hold, naming it and the largest.
fn check_extent(name: &str, points: &[[f32; 3]]) -> Result<()> {
    let largest = points.iter().flatten().fold(0.0f64, |m, &v| m.max((v as f64).abs()));
    if largest > MAX_COORDINATE {
        bail!(
            "{name}: a coordinate reaches {largest:.3e}, beyond the {MAX_COORDINATE:.0e} that f32 arithmetic holds (squared distances overflow); give the cloud in other units, or moved near the origin"
        );
    }
    Ok(())
}

fn sigmoid_mean(logits: Vec<f32>) -> f64 {
    logits.iter().map(|&z| 1.0 / (1.0 + (-z as f64).exp())).sum::<f64>() / logits.len().max(1) as f64
}

/// Refuses clouds a pose cannot rest on or f32 arithmetic cannot hold.
fn check_clouds(src: &[[f32; 3]], tgt: &[[f32; 3]]) -> Result<()> {
    if src.len() < 3 || tgt.len() < 3 {
        bail!(
            "each cloud needs at least 3 finite points (source {}, target {})",
            src.len(),
            tgt.len()
        );
    }
    check_extent("source", src)?;
    check_extent("target", tgt)
}

/// A pair presented to the model: moved by the guess, in the frame of the scale rule, and
/// resampled on the grid the model reads.
struct Presented {
    init: Rigid,
    frame: PairFrame,
    /// Both clouds in model units, as given.
    src: Cloud,
    tgt: Cloud,
    /// The same on the model's first grid (`voxel`, model units; `None`: as given).
    s: Cloud,
    t: Cloud,
    voxel: Option<f64>,
    warnings: Vec<String>,
}

/// The first stage: the guess, the frame (`ScaleRule`), the first grid, density warnings.
fn present(cfg: &Config, src: &[[f32; 3]], tgt: &[[f32; 3]], opts: &RegisterOptions) -> Result<Presented> {
    let init = opts.init.unwrap_or_else(Rigid::identity);
    let moved: Vec<[f32; 3]>;
    let src = match opts.init {
        Some(g) => {
            moved = src.iter().map(|p| g.apply_f32(p)).collect();
            &moved[..]
        }
        None => src,
    };
    let (frame, src, tgt) = frame(opts.scale, src, tgt, opts.voxel)?;
    let (src, tgt) = (frame.src(&src), frame.tgt(&tgt));
    let dl = cfg.preprocessing.grid();
    let voxel = match opts.scale {
        ScaleRule::Auto { .. } => Some(dl),
        _ => opts
            .voxel
            .map(|v| v / frame.unit)
            .or(cfg.preprocessing.voxelize_input.then_some(dl)),
    };
    let (s, t) = match voxel {
        Some(v) => (voxel_subsample(&src, v as f32), voxel_subsample(&tgt, v as f32)),
        None => (src.clone(), tgt.clone()),
    };
    let mut warnings = Vec::new();
    // The automatic grid and the spacing rule set the density themselves.
    if matches!(opts.scale, ScaleRule::AsGiven | ScaleRule::Extent) {
        let ts = opts.training_spacing.filter(|_| !cfg.preprocessing.voxelize_input);
        warnings.extend(density_warnings("source", &s, dl, ts, frame.unit));
        warnings.extend(density_warnings("target", &t, dl, ts, frame.unit));
    }
    Ok(Presented {
        init,
        frame,
        src,
        tgt,
        s,
        t,
        voxel,
        warnings,
    })
}

/// The hypotheses the model registers in one batch: the source as given, or turned by each of
/// the cube's rotations (a model trained on the cube's cell of relative rotations).
struct Hypotheses {
    turns: Vec<Rigid>,
    pyramids: Vec<superreg_data::pyramid::Pyramid>,
    /// Superpoints of the source and the target.
    counts: [usize; 2],
}

/// The second stage: each hypothesis's source voxelized after turning (as the loader
/// voxelizes a turned view) and the pyramids, within the superpoint limits.
fn hypotheses(cfg: &Config, p: &mut Presented, opts: &RegisterOptions) -> Result<Hypotheses> {
    let mut pcfg = cfg.pyramid();
    pcfg.voxelize_input = false;
    pcfg.auto_points = None;
    let turns = if opts.cube_search {
        cube_rotations()
    } else {
        vec![Rigid::identity()]
    };
    let turned: Vec<Cloud> = turns
        .iter()
        .map(|g| {
            let q: Cloud = p.src.iter().map(|x| g.apply_f32(x)).collect();
            match p.voxel {
                Some(v) => voxel_subsample(&q, v as f32),
                None => q,
            }
        })
        .collect();
    let pairs: Vec<crate::pipeline::CloudPair> = turned.iter().map(|c| (c.as_slice(), p.t.as_slice())).collect();
    let pyramids = pyramids(&pairs, &pcfg)?;
    let counts = [
        pyramids[0].levels.last().map_or(0, |l| l.points.len()),
        pyramids[turns.len()].levels.last().map_or(0, |l| l.points.len()),
    ];
    let coarsest = cfg.preprocessing.grid_at(cfg.preprocessing.num_levels - 1) * p.frame.unit;
    if counts.iter().any(|&c| c > opts.max_superpoints) {
        bail!(
            "{} and {} superpoints exceed the cap of {} (the cloud is much larger than the checkpoint's scale): \
             crop it, or resample it with a larger --voxel, or raise --max-superpoints",
            counts[0],
            counts[1],
            opts.max_superpoints
        );
    }
    if counts.iter().any(|&c| c < MIN_SUPERPOINTS) {
        bail!(
            "{} and {} superpoints: too few to determine a pose (at least {MIN_SUPERPOINTS} a cloud); the clouds are tiny for this checkpoint's grid ({coarsest:.3}): give denser clouds, or a finer --voxel",
            counts[0],
            counts[1],
        );
    }
    if counts.iter().any(|&c| c < 8) {
        p.warnings.push(format!(
            "only {counts:?} superpoints: the cloud is small for this checkpoint's grid ({coarsest:.3}); expect a poor estimate"
        ));
    }
    Ok(Hypotheses {
        turns,
        pyramids,
        counts,
    })
}

/// The hypothesis kept and the pose refinement starts from.
struct Choice {
    best: usize,
    /// The network's estimate of the kept hypothesis, on the source as given.
    net: Rigid,
    start: Rigid,
    /// Every hypothesis's correspondences that agree with its estimate.
    support: Vec<usize>,
}

/// The third stage: with ICP and several hypotheses, the orientation search
/// ([`crate::orientation::verdicts`]); otherwise the estimate most correspondences agree with.
fn choose(
    cfg: &Config,
    out: &ModelOutput,
    p: &Presented,
    turns: &[Rigid],
    plan: IcpPlan,
    opts: &RegisterOptions,
) -> Choice {
    let threshold = cfg.head.filters.ransac_threshold;
    let poses = out.head.host_poses();
    let support: Vec<usize> = (0..turns.len())
        .map(|k| {
            let (sp, tp) = (out.src.host_points(k), out.tgt.host_points(k));
            let (i, j) = out.head.pairs[k].all.host_indices();
            agreeing(&sp, &tp, &i, &j, &poses[k], threshold)
        })
        .collect();
    let (best, start) = if opts.refine == Refine::Icp && turns.len() > 1 {
        let hypotheses: Vec<Hypothesis> = (0..turns.len())
            .map(|k| Hypothesis {
                estimate: poses[k].compose(&turns[k]),
                turn: turns[k],
                sp: out.src.host_points(k),
                tp: out.tgt.host_points(k),
                kept: out.head.pairs[k].kept.host_indices(),
            })
            .collect();
        let verdicts = verdicts(&hypotheses, &p.s, &p.t, plan, threshold, opts.vote);
        for (k, v) in verdicts.iter().enumerate() {
            tracing::debug!(
                "orientation {k}: support {}, verdict {:.4} from {:?}",
                support[k],
                v.score,
                v.start
            );
        }
        let best = best_of(&verdicts.iter().map(|v| v.score).collect::<Vec<_>>());
        (best, verdicts[best].pose)
    } else {
        let best = best_of(&support.iter().map(|&n| n as f64).collect::<Vec<_>>());
        (best, poses[best].compose(&turns[best]))
    };
    Choice {
        best,
        net: poses[best].compose(&turns[best]),
        start,
        support,
    }
}

/// The fourth stage: ICP from the chosen start where asked (with its fitness), else the
/// network's estimate.
fn refine_choice(p: &mut Presented, c: &Choice, plan: IcpPlan, opts: &RegisterOptions) -> (Rigid, Option<f64>) {
    if opts.refine == Refine::None {
        return (c.net, None);
    }
    let r = refine(&p.src, &p.tgt, &p.s, &p.t, c.start, plan);
    if r.kept_start {
        p.warnings.push(format!(
            "ICP made the fit worse ({:.0} % of the source on the target at its start, {:.0} % after it): the start is kept",
            100.0 * r.surface[0],
            100.0 * r.surface[1]
        ));
    }
    (r.pose, Some(r.fitness))
}

/// The fifth stage: the evidence for the final `pose` (model units, source as given), with
/// the superpoints of the chosen hypothesis (turned by `turn`).
fn evidence(
    cfg: &Config,
    out: &ModelOutput,
    c: &Choice,
    turn: &Rigid,
    pose: &Rigid,
    p: &mut Presented,
    cell: f64,
) -> Evidence {
    let threshold = cfg.head.filters.ransac_threshold;
    let on_turned = pose.compose(&turn.inverse());
    let (sp, tp) = (out.src.host_points(c.best), out.tgt.host_points(c.best));
    let (ki, kj) = out.head.pairs[c.best].kept.host_indices();
    let (ai, aj) = out.head.pairs[c.best].all.host_indices();
    let (ratio, rms) = surface_fit(&p.s, &p.t, pose, cell);
    let agreeing_kept = agreeing(&sp, &tp, &ki, &kj, &on_turned, threshold);
    // Kabsch fits any three correspondences exactly: agreement among fewer than
    // `MIN_EVIDENCE` checks nothing, and a pose resting on them is no evidence of itself.
    let checked = ki.len() >= MIN_EVIDENCE;
    if !checked {
        p.warnings.push(format!(
            "only {} correspondences kept (at least {MIN_EVIDENCE} check a pose): the result cannot be verified",
            ki.len()
        ));
    }
    let e = Evidence {
        agreement: if checked {
            agreeing_kept as f64 / ki.len() as f64
        } else {
            0.0
        },
        agreeing: agreeing_kept,
        all_agreement: agreeing(&sp, &tp, &ai, &aj, &on_turned, threshold) as f64 / ai.len().max(1) as f64,
        inlier_ratio: ratio,
        residual: rms * p.frame.unit,
        cell: cell * p.frame.unit,
    };
    if cfg.head.filters.filter == superreg_model::filter::Filter::Ransac && e.agreeing < 3 {
        p.warnings.push(format!(
            "RANSAC found no consensus among the {} kept correspondences (fewer than 3 within matcher.ransac_threshold); the pose is weighted Kabsch's",
            ki.len()
        ));
    }
    e
}

/// The kept correspondences of the chosen hypothesis in input units: each source superpoint
/// (on the source as the user gave it) with its weight, and its target partner.
type KeptInInput = (Vec<([f32; 3], f32)>, Vec<[f32; 3]>);

fn kept_in_input(out: &ModelOutput, c: &Choice, turn: &Rigid, p: &Presented) -> KeptInInput {
    let kept = &out.head.pairs[c.best].kept;
    let (ki, kj) = kept.host_indices();
    let w = superreg_kernels::host::floats(kept.weights.clone());
    let (sp, tp) = (out.src.host_points(c.best), out.tgt.host_points(c.best));
    let (back_turn, back_init) = (turn.inverse(), p.init.inverse());
    let targets = kj.iter().map(|&j| p.frame.tgt_to_input(tp[j as usize])).collect();
    let points = ki
        .iter()
        .zip(&w)
        .map(|(&i, &wt)| {
            let q = p.frame.src_to_input(back_turn.apply_f32(&sp[i as usize]));
            (back_init.apply_f32(&q), wt)
        })
        .collect();
    (points, targets)
}

/// Registers `src` onto `tgt` with `model` (trained with `cfg`) in the frame `opts.scale`
/// gives; the transform (and the kept points) come back in input units. The stages:
/// [`present`] (frame and first grid), [`hypotheses`] (turns and pyramids), the forward pass,
/// [`choose`] (the orientation search), [`refine_choice`] (ICP), [`evidence`] and the
/// confidence.
pub fn register(
    cfg: &Config,
    model: &RegistrationModel,
    device: &Device,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    opts: &RegisterOptions,
) -> Result<Registration> {
    check_clouds(src, tgt)?;
    let clock = Instant::now();
    let mut p = present(cfg, src, tgt, opts)?;
    let h = hypotheses(cfg, &mut p, opts)?;
    let preprocess = clock.elapsed().as_secs_f64();
    let mut st = StageTimes::default();
    let out = model.forward_timed(&batch(&h.pyramids, device), Some(&mut st));
    let cell = p.voxel.unwrap_or(cfg.preprocessing.grid());
    let plan = IcpPlan {
        cell,
        reach: opts.icp_threshold.map(|v| v / p.frame.unit),
        iterations: opts.icp_iterations,
    };
    let clock = Instant::now();
    let c = choose(cfg, &out, &p, &h.turns, plan, opts);
    let (pose, fitness) = refine_choice(&mut p, &c, plan, opts);
    let refine_seconds = clock.elapsed().as_secs_f64();
    let turn = h.turns[c.best];
    let evidence = evidence(cfg, &out, &c, &turn, &pose, &mut p, cell);
    let confidence = opts.calibration.probability(&evidence);
    // A NaN confidence is no evidence either way: likely wrong.
    let likely_wrong = confidence.is_nan() || confidence < opts.calibration.likely_wrong_below;
    if likely_wrong {
        p.warnings.push(format!(
            "confidence {confidence:.2}: the result is likely wrong (only {:.0} % of the strongest matches agree with it)",
            100.0 * evidence.agreement
        ));
    }
    if !pose.is_finite() || !p.frame.to_input(&pose).is_finite() {
        bail!(
            "the registration gave a non-finite transform (the clouds' coordinates or their spacing are beyond what f32 arithmetic holds)"
        );
    }
    let back = |q: &Rigid| p.frame.to_input(q).compose(&p.init).to_rows4();
    let logits = |sp: &superreg_model::output::Superpoints| {
        let n = sp.lengths[c.best];
        superreg_kernels::host::floats(sp.overlap_logits.clone().slice([c.best..c.best + 1, 0..n]))
    };
    let (kept_points, kept_targets) = kept_in_input(&out, &c, &turn, &p);
    let kept = kept_points.len();
    Ok(Registration {
        transform: back(&pose),
        network_transform: back(&c.net),
        superpoints: h.counts,
        correspondences: kept,
        inliers: c.support[c.best],
        hypotheses: h.turns.len(),
        mean_weight: kept_points.iter().map(|k| k.1 as f64).sum::<f64>() / kept.max(1) as f64,
        predicted_overlap: [sigmoid_mean(logits(&out.src)), sigmoid_mean(logits(&out.tgt))],
        confidence,
        likely_wrong,
        evidence,
        icp_fitness: fitness,
        frame: FrameReport {
            rule: opts.scale.name(),
            src_centre: p.frame.src_centre,
            tgt_centre: p.frame.tgt_centre,
            unit: p.frame.unit,
        },
        warnings: p.warnings,
        times: RegisterTimes {
            preprocess,
            backbone: st.backbone,
            transformer: st.transformer,
            matching: st.matching,
            solve: st.solve,
            refine: if opts.refine == Refine::Icp {
                refine_seconds
            } else {
                0.0
            },
        },
        kept_points,
        kept_targets,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use superreg_data::PairDataset;
    use superreg_data::demo::{DemoDataset, Split};

    /// `t' = s t + d - R d`: the translation of a pair scaled by `s` and shifted by `d`.
    fn assert_same_up_to(a: &Registration, b: &Registration, s: f64, d: [f64; 3], tol: f64) {
        let (ra, rb) = (a.transform, b.transform);
        for i in 0..3 {
            for k in 0..3 {
                assert!(
                    (ra[i][k] - rb[i][k]).abs() < 1e-4,
                    "R[{i}][{k}]: {} vs {}",
                    ra[i][k],
                    rb[i][k]
                );
            }
            let rd: f64 = (0..3).map(|k| ra[i][k] * d[k]).sum();
            let want = s * ra[i][3] + d[i] - rd;
            assert!((rb[i][3] - want).abs() < tol * s, "t[{i}]: {} vs {want}", rb[i][3]);
        }
    }

    /// Under the object rules a pair registers to the same rotation, with the translation in
    /// its own units, whatever its units and position: in micrometres and in kilometres, both
    /// rescaled to the training spacing (the former extent rule: at any scale); and a pair at
    /// the training scale is taken as it is, moved as a whole.
    #[test]
    fn object_registration_is_invariant_to_units_and_position() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/demo.toml");
        let mut cfg = Config::load(std::path::Path::new(path)).unwrap();
        assert!(cfg.object_scale());
        // The untrained network's weights are near-ties that the dual softmax's product of two
        // normalisations breaks by rounding; the global softmax's argmax is the scores' own, so
        // the frames' invariance is checked where the matcher adds no rounding of its own.
        cfg.head.matcher.kind = superreg_model::matching::MatcherKind::GlobalSoftmax;
        let device = superreg_model::inference_device();
        let model = cfg.model().init(&device);
        let pair = DemoDataset::new(Split::Test, 4, cfg.seed, 0.7).get(2, 7).unwrap();
        let d = [120.0, -35.5, 980.25];
        let moved = |c: &[[f32; 3]], s: f64, d: [f64; 3]| -> Vec<[f32; 3]> {
            c.iter()
                .map(|p| std::array::from_fn(|k| (p[k] as f64 * s + d[k]) as f32))
                .collect()
        };
        let spacing = ScaleRule::Spacing {
            spacing: 0.04,
            points: 717,
        };
        let opts = |scale| RegisterOptions {
            voxel: None,
            refine: Refine::None,
            icp_threshold: None,
            icp_iterations: ICP_ITERATIONS,
            init: None,
            max_superpoints: 10_000,
            scale,
            cube_search: false,
            vote: 1.0,
            training_spacing: None,
            calibration: Calibration::global(),
        };
        for (scale, small, large) in [(ScaleRule::Extent, 1.0, 1e3), (spacing, 1e-3, 1e3)] {
            let opts = opts(scale);
            let run = |s: f64, d: [f64; 3]| {
                let (src, tgt) = (moved(&pair.src, s, d), moved(&pair.tgt, s, d));
                register(&cfg, &model, &device, &src, &tgt, &opts).unwrap()
            };
            let a = run(small, [0.0; 3]);
            let s = large / small;
            let b = run(large, d);
            assert_same_up_to(&a, &b, s, d, 2e-4);
            assert!((b.frame.unit / a.frame.unit - s).abs() < 1e-2 * s);
        }
        // At the training scale the spacing rule keeps the unit, and moves both clouds alike.
        let kept = register(&cfg, &model, &device, &pair.src, &pair.tgt, &opts(spacing)).unwrap();
        assert_eq!(kept.frame.unit, 1.0);
        assert_eq!(kept.frame.src_centre, kept.frame.tgt_centre);
        // The target moved far from the source: the source's centre is brought to it.
        let far = moved(&pair.tgt, 1.0, [5.0, 0.0, 0.0]);
        let apart = register(&cfg, &model, &device, &pair.src, &far, &opts(spacing)).unwrap();
        assert!((apart.frame.tgt_centre[0] - apart.frame.src_centre[0] - 5.0).abs() < 1.0);
    }
}
