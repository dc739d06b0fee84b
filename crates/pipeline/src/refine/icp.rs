//! Point-to-plane ICP from the network's estimate, in model units (`[register] refine =
//! "icp"`). One function for `register` (the user's clouds) and the pair loop of `eval` and
//! validation (a dataset's), so that a benchmark figure measures what `register` does. The pair loop has only the clouds
//! the model sees (a dataset's level 0), so its second stage runs on those, where `register`
//! takes the user's clouds at a third of the grid.

use superreg_geometry::icp::{IcpConfig, IcpResult, estimate_normals, icp_point_to_plane};
use superreg_geometry::transform::Rigid;
use superreg_geometry::voxel::voxel_subsample;

use super::Refined;
use crate::confidence::surface_fit;

/// ICP's settings in model units: the grid `cell`, the first stage's reach (`None`: two cells)
/// and the iterations a stage.
#[derive(Debug, Clone, Copy)]
pub struct IcpPlan {
    pub cell: f64,
    pub reach: Option<f64>,
    pub iterations: usize,
}

/// The iterations a stage unless told otherwise.
pub const ICP_ITERATIONS: usize = 60;

/// ICP from `init`: point-to-plane on the registered clouds `s`, `t` (grid `plan.cell`) within
/// the plan's reach (two cells by default), then on `src`, `tgt` at a third of the grid within
/// a quarter of it, where the samples are fine enough for the precision ICP is asked for.
/// Normals come from the target's 16 nearest neighbours. ICP minimises distances to whatever it
/// pairs within its reach, so from a poor start it can slide a scan along a corridor or off the
/// target (on a lidar pair, 159 m from a start 3.85 m off); its result is kept unless it puts
/// clearly less of the source on the target surface than its start ([`keep_better`]), the
/// share the confidence reads.
pub fn refine(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    s: &[[f32; 3]],
    t: &[[f32; 3]],
    init: Rigid,
    plan: IcpPlan,
) -> Refined {
    let coarse = first_stage(s, t, &estimate_normals(t, 16), init, plan);
    let fine = (plan.cell / 3.0) as f32;
    let (fs, ft) = (voxel_subsample(src, fine), voxel_subsample(tgt, fine));
    let r = stage(
        &fs,
        &ft,
        &estimate_normals(&ft, 16),
        coarse.pose,
        0.25 * plan.reach(),
        plan.iterations,
    );
    keep_better(s, t, plan.cell, init, &r)
}

/// The share of the start's fit (points of the source on the target surface) below which ICP's
/// result counts as worse. Not 1: the share within a cell moves by sampling noise, so the true
/// pose of a demo pair can hold a few tenths of a percent fewer points than a pose 0.03 off.
pub const RUNAWAY: f64 = 0.9;

/// ICP's result `r` from `start`, unless it puts fewer points of `s` within `cell` of `t` than
/// [`RUNAWAY`] of the start's, or is not finite: then the start.
pub fn keep_better(s: &[[f32; 3]], t: &[[f32; 3]], cell: f64, start: Rigid, r: &IcpResult) -> Refined {
    let share = |pose: &Rigid| surface_fit(s, t, pose, cell).0;
    let surface = [share(&start), if r.pose.is_finite() { share(&r.pose) } else { 0.0 }];
    if surface[1] < RUNAWAY * surface[0] || !r.pose.is_finite() {
        return Refined {
            pose: start,
            fitness: surface[0],
            kept_start: true,
            surface,
        };
    }
    Refined {
        pose: r.pose,
        fitness: r.fitness,
        kept_start: false,
        surface,
    }
}

/// [`refine`]'s first stage alone, on the registered clouds with the target's normals
/// (`estimate_normals(t, 16)`) given, so that one estimate serves many starts.
pub fn first_stage(s: &[[f32; 3]], t: &[[f32; 3]], t_normals: &[[f32; 3]], init: Rigid, plan: IcpPlan) -> IcpResult {
    stage(s, t, t_normals, init, plan.reach(), plan.iterations)
}

impl IcpPlan {
    /// The first stage's correspondence distance: two cells unless told.
    pub fn reach(&self) -> f64 {
        self.reach.unwrap_or(2.0 * self.cell)
    }
}

fn stage(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    normals: &[[f32; 3]],
    init: Rigid,
    reach: f64,
    iterations: usize,
) -> IcpResult {
    let cfg = IcpConfig {
        max_correspondence_distance: reach,
        max_iterations: iterations,
        ..IcpConfig::default()
    };
    icp_point_to_plane(a, b, normals, init, &cfg)
}

/// ICP on the pair loop's settings for the demo's pairs (grid 0.08), for the tests.
#[cfg(test)]
pub(crate) const DEMO_PLAN: IcpPlan = IcpPlan {
    cell: 0.08,
    reach: None,
    iterations: ICP_ITERATIONS,
};

#[cfg(test)]
mod tests {
    use super::*;
    use superreg_data::PairDataset;
    use superreg_data::demo::{DemoDataset, Split};
    use superreg_geometry::metrics::pose::{rotation_error_deg, translation_error};

    /// The demo's test pairs (the ModelNet protocol: two crops of 717 points sampled apart,
    /// clipped jitter), each started 6 deg and 0.04 off its known pose, the near misses a
    /// network leaves: ICP on the pair loop's settings (the demo's 0.08 grid) brings the
    /// rotation and the translation back to within the noise of the samples.
    #[test]
    fn icp_corrects_near_misses_on_protocol_pairs() {
        let data = DemoDataset::new(Split::Test, 20, 0, 0.7);
        let plan = DEMO_PLAN;
        let (mut before, mut after) = (Vec::new(), Vec::new());
        for i in 0..data.len() {
            let p = data.get(i, 7 + i as u64).unwrap();
            let axis = [(i as f64).sin(), (i as f64 * 1.7).cos(), 0.5];
            let miss =
                Rigid::from_axis_angle(axis, 6f64.to_radians()).compose(&Rigid::from_translation([0.04, -0.02, 0.01]));
            let init = p.pose.compose(&miss);
            let r = refine(&p.src, &p.tgt, &p.src, &p.tgt, init, plan);
            before.push(rotation_error_deg(&init, &p.pose));
            after.push((
                rotation_error_deg(&r.pose, &p.pose),
                translation_error(&r.pose, &p.pose),
            ));
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let rre: Vec<f64> = after.iter().map(|a| a.0).collect();
        let rte: Vec<f64> = after.iter().map(|a| a.1).collect();
        eprintln!(
            "RRE {:.2} -> {:.3} deg, RTE {:.4}; per pair {rre:.2?}",
            mean(&before),
            mean(&rre),
            mean(&rte)
        );
        assert!(mean(&rre) < 1.5, "mean RRE after ICP {:.3} deg", mean(&rre));
        assert!(mean(&rte) < 0.012, "mean RTE after ICP {:.4}", mean(&rte));
        assert!(rre.iter().filter(|&&e| e < 3.0).count() >= 18, "{rre:.2?}");
    }

    /// ICP that runs away (on a real lidar pair it moved the source 159 m from a start 3.85 m
    /// off) or breaks down (a NaN pose) does not replace its start; ICP that improves the fit
    /// does, even to a pose whose share is within noise of the start's; from far-off starts
    /// `refine` never returns a clearly worse fit than its start.
    #[test]
    fn refinement_keeps_its_start_when_icp_makes_the_fit_worse() {
        let data = DemoDataset::new(Split::Test, 12, 0, 0.7);
        let p = data.get(0, 3).unwrap();
        let icp = |pose: Rigid| IcpResult {
            pose,
            fitness: 0.0,
            inlier_rmse: 0.0,
            iterations: 60,
            converged: false,
        };
        let near = p.pose.compose(&Rigid::from_translation([0.03, 0.0, 0.0]));
        let away = Rigid::from_translation([159.0, 0.0, 0.0]).compose(&near);
        let kept = keep_better(&p.src, &p.tgt, DEMO_PLAN.cell, near, &icp(away));
        assert!(
            kept.kept_start && kept.pose == near && kept.surface[1] == 0.0,
            "{kept:?}"
        );
        let mut nan = away;
        nan.translation.x = f64::NAN;
        assert!(keep_better(&p.src, &p.tgt, DEMO_PLAN.cell, near, &icp(nan)).kept_start);
        let better = keep_better(&p.src, &p.tgt, DEMO_PLAN.cell, near, &icp(p.pose));
        assert!(!better.kept_start && better.pose == p.pose, "{better:?}");
        let plan = IcpPlan {
            reach: Some(0.6),
            ..DEMO_PLAN
        };
        for i in 0..data.len() {
            let p = data.get(i, 3 + i as u64).unwrap();
            let angle = (40.0 + 80.0 * (i as f64 / data.len() as f64)).to_radians();
            let off = Rigid::from_axis_angle([(i as f64).cos(), (i as f64).sin(), 0.3], angle)
                .compose(&Rigid::from_translation([0.3, -0.4, 0.2]));
            let start = p.pose.compose(&off);
            let r = refine(&p.src, &p.tgt, &p.src, &p.tgt, start, plan);
            assert!(
                r.surface[1] >= RUNAWAY * r.surface[0] || r.kept_start,
                "pair {i}: {r:?}"
            );
        }
    }
}
