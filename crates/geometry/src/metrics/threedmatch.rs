//! 3DMatch / 3DLoMatch registration recall (the official protocol): for every ground-truth
//! pair with `j - i > 1`, `p = xi^T Sigma xi / Sigma_00` with `xi = [t; q_xyz]` of
//! `T_gt^-1 T_est` and `Sigma` the pair's `gt.info` matrix; success when `p <= 0.04`. Recall
//! per scene is successes over ground-truth pairs (a missing estimate is a failure); RR is
//! the mean over scenes; RRE and RTE are the mean over scenes of the per-scene medians over
//! successful pairs.

use std::collections::HashMap;

use super::pose::{rotation_error_deg, translation_error};
use super::{mean, median};
use crate::io::threedmatch::{BenchmarkScene, LogEntry};
use crate::transform::Rigid;

/// Success threshold on `p` (0.2^2).
pub const MAX_P: f64 = 0.04;

/// `p` of the 3DMatch protocol, or `None` when the information matrix is unusable (e.g. the
/// all-zero matrix of one 3DLoMatch pair), which counts as a failure.
pub fn transformation_error_p(est: &Rigid, gt: &Rigid, info: &[[f64; 6]; 6]) -> Option<f64> {
    let delta = gt.inverse().compose(est);
    let q = delta.quaternion_wxyz();
    let xi = [
        delta.translation.x,
        delta.translation.y,
        delta.translation.z,
        q[1],
        q[2],
        q[3],
    ];
    let s00 = info[0][0];
    if !(s00.is_finite() && s00 > 0.0) {
        return None;
    }
    let mut p = 0.0;
    for r in 0..6 {
        for c in 0..6 {
            p += xi[r] * info[r][c] * xi[c];
        }
    }
    let p = p / s00;
    p.is_finite().then_some(p)
}

#[derive(Debug, Clone, PartialEq)]
pub struct PairOutcome {
    pub i: usize,
    pub j: usize,
    /// `None` when no estimate was given or the information matrix is unusable.
    pub p: Option<f64>,
    pub success: bool,
    pub rre_deg: Option<f64>,
    pub rte_m: Option<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SceneRecall {
    pub name: String,
    /// Ground-truth pairs evaluated (`j - i > 1`).
    pub pairs: usize,
    pub successes: usize,
    pub recall: f64,
    /// Medians over successful pairs; `None` when there are none.
    pub rre_deg: Option<f64>,
    pub rte_m: Option<f64>,
    pub outcomes: Vec<PairOutcome>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct RecallSummary {
    pub scenes: Vec<SceneRecall>,
    pub recall: f64,
    /// Means of the per-scene medians, over the scenes that have them.
    pub rre_deg: Option<f64>,
    pub rte_m: Option<f64>,
}

/// Evaluates one scene's estimates (in `gt.log` orientation: the pose of `(i, j)` maps
/// fragment `j` into fragment `i`).
pub fn scene_recall(scene: &BenchmarkScene, estimates: &[LogEntry]) -> SceneRecall {
    let est: HashMap<(usize, usize), &Rigid> = estimates.iter().map(|e| ((e.i, e.j), &e.pose)).collect();
    let info: HashMap<(usize, usize), &[[f64; 6]; 6]> = scene.info.iter().map(|e| ((e.i, e.j), &e.info)).collect();
    let mut outcomes = Vec::new();
    for gt in scene.gt.iter().filter(|g| g.j > g.i + 1) {
        let e = est.get(&(gt.i, gt.j));
        let p = match (e, info.get(&(gt.i, gt.j))) {
            (Some(e), Some(info)) => transformation_error_p(e, &gt.pose, info),
            _ => None,
        };
        let success = p.is_some_and(|p| p <= MAX_P);
        outcomes.push(PairOutcome {
            i: gt.i,
            j: gt.j,
            p,
            success,
            rre_deg: e.map(|e| rotation_error_deg(e, &gt.pose)),
            rte_m: e.map(|e| translation_error(e, &gt.pose)),
        });
    }
    let ok: Vec<&PairOutcome> = outcomes.iter().filter(|o| o.success).collect();
    let pairs = outcomes.len();
    SceneRecall {
        name: scene.name.clone(),
        pairs,
        successes: ok.len(),
        recall: if pairs == 0 {
            0.0
        } else {
            ok.len() as f64 / pairs as f64
        },
        rre_deg: median(&ok.iter().filter_map(|o| o.rre_deg).collect::<Vec<_>>()),
        rte_m: median(&ok.iter().filter_map(|o| o.rte_m).collect::<Vec<_>>()),
        outcomes,
    }
}

/// Evaluates all scenes; `estimates[k]` belongs to `scenes[k]`.
pub fn registration_recall(scenes: &[BenchmarkScene], estimates: &[Vec<LogEntry>]) -> RecallSummary {
    let results: Vec<SceneRecall> = scenes.iter().zip(estimates).map(|(s, e)| scene_recall(s, e)).collect();
    RecallSummary {
        recall: mean(&results.iter().map(|s| s.recall).collect::<Vec<_>>()).unwrap_or(0.0),
        rre_deg: mean(&results.iter().filter_map(|s| s.rre_deg).collect::<Vec<_>>()),
        rte_m: mean(&results.iter().filter_map(|s| s.rte_m).collect::<Vec<_>>()),
        scenes: results,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::threedmatch::InfoEntry;

    fn diag_info(v: [f64; 6]) -> [[f64; 6]; 6] {
        std::array::from_fn(|r| std::array::from_fn(|c| if r == c { v[r] } else { 0.0 }))
    }

    #[test]
    fn p_by_hand() {
        let gt = Rigid::from_euler_xyz(0.1, 0.2, 0.3).compose(&Rigid::from_translation([1.0, 2.0, 3.0]));
        let info = diag_info([2.0, 2.0, 2.0, 8.0, 8.0, 8.0]);
        // Translation-only perturbation in the ground-truth frame: p = |dt|^2.
        let est = gt.compose(&Rigid::from_translation([0.1, 0.0, 0.1]));
        assert!((transformation_error_p(&est, &gt, &info).unwrap() - 0.02).abs() < 1e-12);
        // Rotation of angle a about z: q_z = sin(a/2); p = 8 sin^2(a/2) / 2.
        let a: f64 = 0.2;
        let est = gt.compose(&Rigid::from_axis_angle([0.0, 0.0, 1.0], a));
        let want = 4.0 * (a / 2.0).sin().powi(2);
        assert!((transformation_error_p(&est, &gt, &info).unwrap() - want).abs() < 1e-12);
        assert!(transformation_error_p(&est, &gt, &[[0.0; 6]; 6]).is_none());
    }

    #[test]
    fn recall_counts_only_non_consecutive_pairs_and_missing_fail() {
        let entry = |i, j, pose| LogEntry {
            i,
            j,
            n_frames: 50,
            pose,
        };
        let scene = BenchmarkScene {
            name: "s".into(),
            gt: vec![
                entry(0, 1, Rigid::identity()),
                entry(0, 2, Rigid::identity()),
                entry(0, 3, Rigid::identity()),
                entry(1, 5, Rigid::identity()),
            ],
            info: [(0, 1), (0, 2), (0, 3), (1, 5)]
                .iter()
                .map(|&(i, j)| InfoEntry {
                    i,
                    j,
                    n: 50,
                    info: diag_info([1.0; 6]),
                })
                .collect(),
            overlap: None,
        };
        let est = vec![
            entry(0, 2, Rigid::from_translation([0.1, 0.0, 0.0])), // p = 0.01: success
            entry(0, 3, Rigid::from_translation([0.3, 0.0, 0.0])), // p = 0.09: failure
                                                                   // (1, 5) missing: failure. (0, 1) is consecutive and not counted.
        ];
        let r = scene_recall(&scene, &est);
        assert_eq!(r.pairs, 3);
        assert_eq!(r.successes, 1);
        assert!((r.recall - 1.0 / 3.0).abs() < 1e-12);
        assert!((r.rte_m.unwrap() - 0.1).abs() < 1e-12);
        assert_eq!(r.rre_deg, Some(0.0));
        let all = registration_recall(&[scene.clone(), scene], &[est, vec![]]);
        assert!((all.recall - 1.0 / 6.0).abs() < 1e-12);
        assert!((all.rte_m.unwrap() - 0.1).abs() < 1e-12);
    }
}
