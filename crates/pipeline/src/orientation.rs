//! The orientation search of a checkpoint trained on the cube's cell of relative rotations
//! (`dataset.rotation = "any"`): `register` runs the source in the cube's 24 rotations, each
//! gives an estimate, and one is kept. Which one decides the result wherever the network is
//! unsure. The support (how many of its correspondences agree with its estimate) is the
//! network's own vote, and a network that has not learned a shape's parts agrees with a flip
//! of a symmetric part as readily as with the truth. The surface fit alone picks a room's
//! flipped floor. So an estimate is judged after ICP's first stage by the two together
//! (BENCHMARKS.md, "The orientation search": the rules compared on development pairs).
//!
//! ICP starts twice a turn: from the network's estimate, and from the turn alone (the clouds'
//! centroids together: the model frame centres each cloud). Where the network has not learned
//! a shape its estimate can start ICP further from the truth than the bare turn does, and the
//! better fit of the two, weighed by the same vote, is the turn's verdict.
//!
//! The vote counts as much as the network has earned: its agreement share enters raised to
//! the checkpoint's own held-out success before ICP (`vote`, 0 to 1). A network that
//! registers its rooms' views keeps the product; one that registers none of its objects' views
//! on its own leaves the verdict to the surface, which picks a right turn more often there.

use rayon::prelude::*;
use superreg_geometry::icp::estimate_normals;
use superreg_geometry::transform::Rigid;

use crate::confidence::{agreeing, surface_fit};
use crate::refine::IcpPlan;
use crate::refine::icp::first_stage;

/// One orientation of the source as the network saw it.
pub struct Hypothesis {
    /// The network's estimate, the unturned source into the target (model units).
    pub estimate: Rigid,
    /// The turn the source was given before the network saw it.
    pub turn: Rigid,
    /// The turned source's superpoints and the target's.
    pub sp: Vec<[f32; 3]>,
    pub tp: Vec<[f32; 3]>,
    /// The kept correspondences, as superpoint indices into `sp` and `tp`.
    pub kept: (Vec<u32>, Vec<u32>),
}

/// Where a hypothesis's ICP started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// The network's estimate.
    Network,
    /// The turn alone, the clouds' centroids together.
    Turn,
}

/// A hypothesis's verdict, 0 to 1, and the start that earned it.
#[derive(Debug, Clone, Copy)]
pub struct Verdict {
    pub score: f64,
    pub start: Start,
    /// The start's pose, the unturned source into the target.
    pub pose: Rigid,
}

/// Each hypothesis's verdict: the better of its two starts (the network's on a tie).
pub fn verdicts(
    hypotheses: &[Hypothesis],
    s: &[[f32; 3]],
    t: &[[f32; 3]],
    plan: IcpPlan,
    threshold: f64,
    vote: f64,
) -> Vec<Verdict> {
    let t_normals = estimate_normals(t, 16);
    hypotheses
        .par_iter()
        .map(|h| {
            let judge = |start: Start| {
                let pose = match start {
                    Start::Network => h.estimate,
                    Start::Turn => h.turn,
                };
                Verdict {
                    score: verdict(h, pose, s, t, &t_normals, plan, threshold, vote),
                    start,
                    pose,
                }
            };
            let (net, turn) = (judge(Start::Network), judge(Start::Turn));
            if turn.score > net.score { turn } else { net }
        })
        .collect()
}

/// ICP's first stage from `start` on the registered clouds `s`, `t`, then the share of `s`
/// within a cell of `t` times the vote: the share of the hypothesis's kept correspondences
/// within `threshold` of their partners under the refined pose, raised to `vote` (`0^0 = 1`:
/// no vote is no veto).
#[allow(clippy::too_many_arguments)]
fn verdict(
    h: &Hypothesis,
    start: Rigid,
    s: &[[f32; 3]],
    t: &[[f32; 3]],
    t_normals: &[[f32; 3]],
    plan: IcpPlan,
    threshold: f64,
    vote: f64,
) -> f64 {
    let refined = first_stage(s, t, t_normals, start, plan).pose;
    let (surface, _) = surface_fit(s, t, &refined, plan.cell);
    let on_turned = refined.compose(&h.turn.inverse());
    let agree = agreeing(&h.sp, &h.tp, &h.kept.0, &h.kept.1, &on_turned, threshold);
    surface * (agree as f64 / h.kept.0.len().max(1) as f64).powf(vote)
}

/// The index of the largest score, the first on a tie (0 when there is none).
pub fn best_of(scores: &[f64]) -> usize {
    (0..scores.len())
        .max_by(|&a, &b| scores[a].total_cmp(&scores[b]).then(b.cmp(&a)))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use superreg_data::PairDataset;
    use superreg_data::demo::{DemoDataset, Split};
    use superreg_geometry::neighbors::KdIndex;
    use superreg_geometry::voxel::voxel_subsample;

    /// Superpoints of `src` paired with the target superpoint nearest to `pose` of each, as a
    /// network whose correspondences all agree with `pose` would pair them.
    fn agreeing_with(pose: &Rigid, sp: &[[f32; 3]], tp: &[[f32; 3]]) -> (Vec<u32>, Vec<u32>) {
        let moved: Vec<[f32; 3]> = sp.iter().map(|p| pose.apply_f32(p)).collect();
        let nearest = KdIndex::new(tp).nearest(&moved);
        (0..sp.len() as u32)
            .zip(nearest)
            .filter_map(|(i, n)| n.map(|(j, _)| (i, j)))
            .unzip()
    }

    /// Share of `a` moved by `pose` with a point of `b` within `r`, by brute force in f64.
    fn share_within(a: &[[f32; 3]], b: &[[f32; 3]], pose: &Rigid, r: f64) -> f64 {
        let near = a.iter().filter(|p| {
            let m = pose.apply_f32(p);
            b.iter()
                .any(|q| (0..3).map(|k| (m[k] as f64 - q[k] as f64).powi(2)).sum::<f64>() < r * r)
        });
        near.count() as f64 / a.len() as f64
    }

    /// The demo's test pairs (two crops of one shape, 717 points each, grid 0.08). Without ICP
    /// iterations a verdict is the surface share times the agreement, both counted by brute
    /// force here. With them, the true pose with correspondences that agree with it beats the
    /// source flipped by 180 deg about its centre with correspondences that agree with the flip
    /// (a network voting for a symmetric part's flip) and the true pose with correspondences
    /// that agree with nothing (a network that has not learned the shape); `best_of` keeps it.
    #[test]
    fn the_truth_beats_a_self_consistent_flip_and_an_unlearned_vote() {
        let data = DemoDataset::new(Split::Test, 12, 0, 0.7);
        let plan = crate::refine::icp::DEMO_PLAN;
        let mut truth_won = 0;
        for i in 0..data.len() {
            let p = data.get(i, 3 + i as u64).unwrap();
            let (sp, tp) = (voxel_subsample(&p.src, 0.16), voxel_subsample(&p.tgt, 0.16));
            let c = sp.iter().fold([0.0; 3], |a, q| {
                [a[0] + q[0] as f64, a[1] + q[1] as f64, a[2] + q[2] as f64]
            });
            let c = c.map(|v| v / sp.len() as f64);
            let flip = Rigid::from_translation(c)
                .compose(&Rigid::from_axis_angle([0.3, 0.2, 1.0], std::f64::consts::PI))
                .compose(&Rigid::from_translation(c.map(|v| -v)));
            let flipped = p.pose.compose(&flip);
            let n = sp.len() as u32;
            let scattered = (
                (0..n).collect(),
                (0..n).map(|k| (k * 7 + 3) % tp.len() as u32).collect(),
            );
            let hypothesis = |estimate: Rigid, kept| Hypothesis {
                estimate,
                turn: Rigid::identity(),
                sp: sp.clone(),
                tp: tp.clone(),
                kept,
            };
            let hs = [
                hypothesis(flipped, agreeing_with(&flipped, &sp, &tp)),
                hypothesis(p.pose, agreeing_with(&p.pose, &sp, &tp)),
                hypothesis(p.pose, scattered),
            ];
            let still_plan = IcpPlan { iterations: 0, ..plan };
            let normals = estimate_normals(&p.tgt, 16);
            let still = verdict(&hs[1], p.pose, &p.src, &p.tgt, &normals, still_plan, 0.16, 1.0);
            let (ki, kj) = &hs[1].kept;
            let agree = ki
                .iter()
                .zip(kj)
                .filter(|&(&a, &b)| share_within(&[sp[a as usize]], &[tp[b as usize]], &p.pose, 0.16) > 0.0)
                .count() as f64
                / ki.len() as f64;
            let surface = share_within(&p.src, &p.tgt, &p.pose, 0.08);
            let want = surface * agree;
            assert!((still - want).abs() < 1e-9, "pair {i}: verdict {still} against {want}");
            // A network that has earned no vote leaves the verdict to the surface; half a vote
            // counts the square root.
            let unvoted = verdict(&hs[2], p.pose, &p.src, &p.tgt, &normals, still_plan, 0.16, 0.0);
            assert!(
                (unvoted - surface).abs() < 1e-9,
                "pair {i}: {unvoted} against {surface}"
            );
            let half = verdict(&hs[1], p.pose, &p.src, &p.tgt, &normals, still_plan, 0.16, 0.5);
            assert!(
                (half - surface * (want / surface).sqrt()).abs() < 1e-9,
                "pair {i}: {half}"
            );
            let v: Vec<f64> = verdicts(&hs, &p.src, &p.tgt, plan, 0.16, 1.0)
                .iter()
                .map(|v| v.score)
                .collect();
            eprintln!("pair {i}: verdicts (flip, truth, unlearned) {v:.3?}; the truth's without ICP {want:.3}");
            assert!(
                v[2] < 0.5 * v[1],
                "pair {i}: an unlearned vote {:.3} against the truth's {:.3}",
                v[2],
                v[1]
            );
            if v[1] > v[0] {
                truth_won += 1;
                assert_eq!(best_of(&v), 1);
            }
        }
        assert!(
            truth_won >= data.len() - 1,
            "the flip won {} of {} pairs",
            data.len() - truth_won,
            data.len()
        );
    }

    /// A network whose correspondences are right but whose estimate is a flip: the turn alone
    /// (10 deg from the truth, the clouds' centroids together) starts ICP into the truth, and
    /// the verdict keeps that start with the vote of the correspondences.
    #[test]
    fn the_bare_turn_starts_icp_where_the_network_estimate_is_wrong() {
        let data = DemoDataset::new(Split::Test, 4, 0, 0.7);
        let plan = crate::refine::icp::DEMO_PLAN;
        for i in 0..data.len() {
            let p = data.get(i, 11 + i as u64).unwrap();
            let n = p.src.len() as f64;
            let c = p
                .src
                .iter()
                .fold([0.0; 3], |a, q| [0, 1, 2].map(|k| a[k] + q[k] as f64 / n));
            let src: Vec<[f32; 3]> = p
                .src
                .iter()
                .map(|q| [0, 1, 2].map(|k| (q[k] as f64 - c[k]) as f32))
                .collect();
            let truth = Rigid::from_axis_angle([0.4, -0.7, 0.2], 2.0 + i as f64);
            let tgt: Vec<[f32; 3]> = src.iter().map(|q| truth.apply_f32(q)).collect();
            let (sp, tp) = (voxel_subsample(&src, 0.16), voxel_subsample(&tgt, 0.16));
            let turn = truth.compose(&Rigid::from_axis_angle([1.0, 1.0, 0.0], 10f64.to_radians()));
            let flip = Rigid::from_axis_angle([0.3, 0.2, 1.0], std::f64::consts::PI).compose(&truth);
            let turned: Vec<[f32; 3]> = sp.iter().map(|q| turn.apply_f32(q)).collect();
            let on_turned = truth.compose(&turn.inverse());
            let h = Hypothesis {
                estimate: flip,
                turn,
                kept: agreeing_with(&on_turned, &turned, &tp),
                sp: turned,
                tp,
            };
            let v = verdicts(std::slice::from_ref(&h), &src, &tgt, plan, 0.16, 1.0)[0];
            let from_net = verdict(&h, flip, &src, &tgt, &estimate_normals(&tgt, 16), plan, 0.16, 1.0);
            assert_eq!(
                v.start,
                Start::Turn,
                "pair {i}: {v:?}, the network's start {from_net:.3}"
            );
            assert!(
                v.score > 0.8 && v.score > 2.0 * from_net,
                "pair {i}: {v:?} against {from_net:.3}"
            );
            assert_eq!(v.pose, turn);
        }
    }

    #[test]
    fn best_of_keeps_the_first_of_equals() {
        assert_eq!(best_of(&[0.2, 0.5, 0.5, 0.1]), 1);
        assert_eq!(best_of(&[]), 0);
    }
}
