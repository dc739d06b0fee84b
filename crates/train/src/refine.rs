//! The pose refinement that ends a registration when the config's `[register] refine` asks
//! for it: point-to-plane ICP from the network's estimate, in model units. One function for
//! `register` (the user's clouds) and the pair loop of `eval` and validation (a dataset's), so
//! that a benchmark figure measures what `register` does. The pair loop has only the clouds
//! the model sees (a dataset's level 0), so its second stage runs on those, where `register`
//! takes the user's clouds at a third of the grid.

use superreg_geometry::icp::{IcpConfig, IcpResult, estimate_normals, icp_point_to_plane};
use superreg_geometry::transform::Rigid;
use superreg_geometry::voxel::voxel_subsample;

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
/// Normals come from the target's 16 nearest neighbours.
pub fn refine(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    s: &[[f32; 3]],
    t: &[[f32; 3]],
    init: Rigid,
    plan: IcpPlan,
) -> IcpResult {
    let coarse = first_stage(s, t, &estimate_normals(t, 16), init, plan);
    let fine = (plan.cell / 3.0) as f32;
    let (fs, ft) = (voxel_subsample(src, fine), voxel_subsample(tgt, fine));
    stage(
        &fs,
        &ft,
        &estimate_normals(&ft, 16),
        coarse.pose,
        0.25 * plan.reach(),
        plan.iterations,
    )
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
}
