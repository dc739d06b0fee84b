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
use superreg_geometry::scale::PairFrame;
use superreg_geometry::transform::{Rigid, cube_rotations};
use superreg_model::RegistrationModel;
use superreg_model::filter::FilterConfig;
use superreg_model::model::StageTimes;
use superreg_model::output::ModelOutput;

use crate::calibration::Calibration;
use crate::confidence::{Evidence, agreeing, surface_fit};
use crate::features::{Preparation, PreparedCloud, prepare_cloud};
use crate::frame::{Cloud, ScaleRule, frame};
use crate::orientation::{Hypothesis, best_of, verdicts};
use crate::prepare::ModelGrid;
use crate::refine::{Clouds, IcpPlan, Refine};

/// Options of one registration.
#[derive(Debug, Clone)]
pub struct RegisterOptions {
    /// Resample both clouds on this grid first, in input units (with the automatic grid: the
    /// size of one grid cell, instead of the clouds' own).
    pub voxel: Option<f64>,
    /// How the network's estimate is refined (`[register] refine`, [`crate::refine`]); with a
    /// refinement, a checkpoint trained for it searches the cube's 24 orientations by ICP's
    /// verdicts.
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

/// Kept correspondences below which their agreement with the pose checks nothing: twice the
/// three that determine it.
pub const MIN_EVIDENCE: usize = 6;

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

/// How a pair is framed, decided before its clouds are prepared: the guess the source is moved
/// by, the frame of the scale rule, the first grid (model units; `None`: as given), whether the
/// clouds' density is checked, and the seconds it took.
#[derive(Debug, Clone)]
pub struct Framing {
    pub init: Rigid,
    pub frame: PairFrame,
    pub voxel: Option<f64>,
    pub check_density: bool,
    pub seconds: f64,
}

impl Framing {
    /// How a cloud of the pair is prepared, named `name`, tried in `turns`.
    pub fn preparation<'a>(
        &self,
        name: &'a str,
        turns: &'a [Rigid],
        opts: &RegisterOptions,
        grid: &ModelGrid,
    ) -> Preparation<'a> {
        Preparation {
            name,
            voxel: self.voxel,
            turns,
            max_superpoints: opts.max_superpoints,
            unit: self.frame.unit,
            density: self
                .check_density
                .then(|| opts.training_spacing.filter(|_| !grid.pyramid.voxelize_input)),
        }
    }

    /// The first grid of a frame of `unit` under `opts` (model units).
    pub fn first_grid(grid: &ModelGrid, opts: &RegisterOptions, unit: f64) -> Option<f64> {
        match opts.scale {
            ScaleRule::Auto { .. } => Some(grid.cell),
            _ => opts
                .voxel
                .map(|v| v / unit)
                .or(grid.pyramid.voxelize_input.then_some(grid.cell)),
        }
    }
}

/// The orientations a registration tries: the cube's 24 for a checkpoint trained on its cell
/// of relative rotations, else the identity alone.
pub fn turns(opts: &RegisterOptions) -> Vec<Rigid> {
    if opts.cube_search {
        cube_rotations()
    } else {
        vec![Rigid::identity()]
    }
}

/// The first stage: the guess and the frame (`ScaleRule`), both clouds in model units, and
/// the first grid they are to be put on. (The second is [`prepare_cloud`] for each cloud, the
/// third the transformer and heads over the pairs of turns.)
fn present(
    grid: &ModelGrid,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    opts: &RegisterOptions,
) -> Result<(Framing, Cloud, Cloud)> {
    let clock = Instant::now();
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
    let framing = Framing {
        init,
        frame,
        voxel: Framing::first_grid(grid, opts, frame.unit),
        // The automatic grid and the spacing rule set the density themselves.
        check_density: matches!(opts.scale, ScaleRule::AsGiven | ScaleRule::Extent),
        seconds: clock.elapsed().as_secs_f64(),
    };
    Ok((framing, src, tgt))
}

/// A pair presented to the model: its framing, and both clouds in model units, as given and
/// on the model's first grid.
struct Presented<'a> {
    init: Rigid,
    frame: PairFrame,
    src: &'a [[f32; 3]],
    tgt: &'a [[f32; 3]],
    s: &'a [[f32; 3]],
    t: &'a [[f32; 3]],
    voxel: Option<f64>,
    warnings: Vec<String>,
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

/// The fourth stage: with ICP and several hypotheses, the orientation search
/// ([`crate::orientation::verdicts`]); otherwise the estimate most correspondences agree with.
fn choose(
    filters: &FilterConfig,
    out: &ModelOutput,
    p: &Presented,
    turns: &[Rigid],
    plan: IcpPlan,
    opts: &RegisterOptions,
) -> Choice {
    let threshold = filters.ransac_threshold;
    let poses = out.head.host_poses();
    let support: Vec<usize> = (0..turns.len())
        .map(|k| {
            let (sp, tp) = (out.src.host_points(k), out.tgt.host_points(k));
            let (i, j) = out.head.pairs[k].all.host_indices();
            agreeing(&sp, &tp, &i, &j, &poses[k], threshold)
        })
        .collect();
    let (best, start) = if opts.refine.refines() && turns.len() > 1 {
        let hypotheses: Vec<Hypothesis> = (0..turns.len())
            .map(|k| Hypothesis {
                estimate: poses[k].compose(&turns[k]),
                turn: turns[k],
                sp: out.src.host_points(k),
                tp: out.tgt.host_points(k),
                kept: out.head.pairs[k].kept.host_indices(),
            })
            .collect();
        let verdicts = verdicts(&hypotheses, p.s, p.t, plan, threshold, opts.vote);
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

/// The fifth stage: the refinement from the chosen start where asked (with its fitness),
/// else the network's estimate.
fn refine_choice(p: &mut Presented, c: &Choice, plan: IcpPlan, opts: &RegisterOptions) -> (Rigid, Option<f64>) {
    let clouds = Clouds {
        src: p.src,
        tgt: p.tgt,
        s: p.s,
        t: p.t,
    };
    let Some(r) = opts.refine.run(clouds, c.start, plan) else {
        return (c.net, None);
    };
    if r.kept_start {
        let method = opts.refine.describe().unwrap_or("the refinement");
        p.warnings.push(format!(
            "{method} made the fit worse ({:.0} % of the source on the target at its start, {:.0} % after it): the start is kept",
            100.0 * r.surface[0],
            100.0 * r.surface[1]
        ));
    }
    (r.pose, Some(r.fitness))
}

/// The sixth stage: the evidence for the final `pose` (model units, source as given), with
/// the superpoints of the chosen hypothesis (turned by `turn`).
fn evidence(
    filters: &FilterConfig,
    out: &ModelOutput,
    c: &Choice,
    turn: &Rigid,
    pose: &Rigid,
    p: &mut Presented,
    cell: f64,
) -> Evidence {
    let threshold = filters.ransac_threshold;
    let on_turned = pose.compose(&turn.inverse());
    let (sp, tp) = (out.src.host_points(c.best), out.tgt.host_points(c.best));
    let (ki, kj) = out.head.pairs[c.best].kept.host_indices();
    let (ai, aj) = out.head.pairs[c.best].all.host_indices();
    let (ratio, rms) = surface_fit(p.s, p.t, pose, cell);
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
    if filters.filter == superreg_model::filter::Filter::Ransac && e.agreeing < 3 {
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

/// Registers `src` onto `tgt` with `model` (reading `grid`) in the frame `opts.scale` gives;
/// the transform (and the kept points) come back in input units. The stages: [`present`]
/// (the frame), the features of both clouds ([`prepare_cloud`]: the first grid, the source's
/// turns, the pyramids, the backbone; the target's once for every turn), then
/// [`register_prepared`].
pub fn register(
    grid: &ModelGrid,
    model: &RegistrationModel,
    device: &Device,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    opts: &RegisterOptions,
) -> Result<Registration> {
    check_clouds(src, tgt)?;
    let (framing, src, tgt) = present(grid, src, tgt, opts)?;
    let turns = turns(opts);
    let how = |name, turns| framing.preparation(name, turns, opts, grid);
    let s = prepare_cloud(grid, model, device, src, &how("source", &turns))?;
    let t = prepare_cloud(grid, model, device, tgt, &how("target", &[Rigid::identity()]))?;
    register_prepared(grid, model, &s, &t, &framing, opts)
}

/// Registers the prepared `src` onto `tgt` (each prepared once, perhaps for many pairs) in
/// `framing`. The stages: the pairs of every turn of the source with the target through the
/// transformer and the head, [`choose`] (the orientation search), [`refine_choice`] (the
/// refinement), [`evidence`], [`judge`] (the confidence) and [`report`].
pub fn register_prepared(
    grid: &ModelGrid,
    model: &RegistrationModel,
    src: &PreparedCloud,
    tgt: &PreparedCloud,
    framing: &Framing,
    opts: &RegisterOptions,
) -> Result<Registration> {
    let turns = &src.turns;
    let mut st = StageTimes {
        backbone: src.seconds[1] + tgt.seconds[1],
        ..StageTimes::default()
    };
    let out = model.match_features(
        &src.features,
        &tgt.features.select(&vec![0; turns.len()]),
        Some(&mut st),
    );
    let mut p = Presented {
        init: framing.init,
        frame: framing.frame,
        src: &src.points,
        tgt: &tgt.points,
        s: &src.on_grid,
        t: &tgt.on_grid,
        voxel: framing.voxel,
        warnings: src.warnings.iter().chain(&tgt.warnings).cloned().collect(),
    };
    let cell = p.voxel.unwrap_or(grid.cell);
    let filters = &model.head.config.filters;
    let plan = IcpPlan {
        cell,
        reach: opts.icp_threshold.map(|v| v / p.frame.unit),
        iterations: opts.icp_iterations,
    };
    let clock = Instant::now();
    let c = choose(filters, &out, &p, turns, plan, opts);
    let (pose, fitness) = refine_choice(&mut p, &c, plan, opts);
    let refine_seconds = clock.elapsed().as_secs_f64();
    let evidence = evidence(filters, &out, &c, &turns[c.best], &pose, &mut p, cell);
    let (confidence, likely_wrong) = judge(&evidence, &mut p, opts);
    if !pose.is_finite() || !p.frame.to_input(&pose).is_finite() {
        bail!(
            "the registration gave a non-finite transform (the clouds' coordinates or their spacing are beyond what f32 arithmetic holds)"
        );
    }
    let times = RegisterTimes {
        preprocess: framing.seconds + src.seconds[0] + tgt.seconds[0],
        backbone: st.backbone,
        transformer: st.transformer,
        matching: st.matching,
        solve: st.solve,
        refine: if opts.refine.refines() { refine_seconds } else { 0.0 },
    };
    let outcome = Outcome {
        pose,
        fitness,
        evidence,
        confidence,
        likely_wrong,
        times,
    };
    Ok(report(
        &out,
        p,
        turns,
        [src.superpoints, tgt.superpoints],
        &c,
        outcome,
        opts,
    ))
}

/// The seventh stage: the confidence the calibration gives the evidence, and whether the result
/// is likely wrong (with its warning).
fn judge(evidence: &Evidence, p: &mut Presented, opts: &RegisterOptions) -> (f64, bool) {
    let confidence = opts.calibration.probability(evidence);
    // A NaN confidence is no evidence either way: likely wrong.
    let likely_wrong = confidence.is_nan() || confidence < opts.calibration.likely_wrong_below;
    if likely_wrong {
        p.warnings.push(format!(
            "confidence {confidence:.2}: the result is likely wrong (only {:.0} % of the strongest matches agree with it)",
            100.0 * evidence.agreement
        ));
    }
    (confidence, likely_wrong)
}

/// What the stages after the forward pass found: the final pose (model units, the source as
/// given), ICP's fitness, the evidence and its confidence, the times.
struct Outcome {
    pose: Rigid,
    fitness: Option<f64>,
    evidence: Evidence,
    confidence: f64,
    likely_wrong: bool,
    times: RegisterTimes,
}

/// The last stage: the result in input units, with the figures behind it.
fn report(
    out: &ModelOutput,
    p: Presented,
    turns: &[Rigid],
    counts: [usize; 2],
    c: &Choice,
    o: Outcome,
    opts: &RegisterOptions,
) -> Registration {
    let turn = turns[c.best];
    let back = |q: &Rigid| p.frame.to_input(q).compose(&p.init).to_rows4();
    let logits = |sp: &superreg_model::output::Superpoints| {
        let n = sp.lengths[c.best];
        superreg_kernels::host::floats(sp.overlap_logits.clone().slice([c.best..c.best + 1, 0..n]))
    };
    let (kept_points, kept_targets) = kept_in_input(out, c, &turn, &p);
    let kept = kept_points.len();
    Registration {
        transform: back(&o.pose),
        network_transform: back(&c.net),
        superpoints: counts,
        correspondences: kept,
        inliers: c.support[c.best],
        hypotheses: turns.len(),
        mean_weight: kept_points.iter().map(|k| k.1 as f64).sum::<f64>() / kept.max(1) as f64,
        predicted_overlap: [sigmoid_mean(logits(&out.src)), sigmoid_mean(logits(&out.tgt))],
        confidence: o.confidence,
        likely_wrong: o.likely_wrong,
        evidence: o.evidence,
        icp_fitness: o.fitness,
        frame: FrameReport {
            rule: opts.scale.name(),
            src_centre: p.frame.src_centre,
            tgt_centre: p.frame.tgt_centre,
            unit: p.frame.unit,
        },
        warnings: p.warnings,
        times: o.times,
        kept_points,
        kept_targets,
    }
}
