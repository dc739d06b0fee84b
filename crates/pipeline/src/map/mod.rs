//! `map`: one aligned cloud from a folder of scans. Each candidate pair is registered as
//! `register` registers it (the checkpoint's frame, the orientation search, ICP, the
//! confidence), and every registered pair goes into a pose graph
//! ([`superreg_geometry::pose_graph`]) weighted by its confidence's log-odds ([`edge_weight`]),
//! whose robust kernel prunes
//! the pairs the others disagree with. Pairs are not dropped by the confidence's "likely
//! wrong" flag: its threshold is one for every checkpoint, while its ranking holds within a
//! folder (on the bunny's seven range scans every right registration had a higher confidence
//! than every wrong one, yet 8 of the 10 right ones were flagged), so the weight keeps the
//! ranking and the graph's consistency decides. A folder that falls apart is mapped group by
//! group.
//!
//! Candidates: every pair while the folder is small (`all_pairs_up_to` scans); with
//! `sequential` (an ordered sequence) the neighbours are odometry edges, trusted, and beyond
//! that size only pairs within `window` scans of each other are tried.

mod edges;
pub mod outputs;
mod partners;

use std::path::Path;
use std::time::Instant;

use anyhow::{Result, bail};
use burn::tensor::Device;
use serde::Serialize;
use superreg_geometry::PointCloud;
use superreg_geometry::pose_graph::{Edge, GraphOptions, Solution, solve};
use superreg_geometry::transform::Rigid;
use superreg_model::RegistrationModel;

use crate::prepare::ModelGrid;
use crate::register::RegisterOptions;

pub use edges::{SharedFrame, shared_frame};

/// Which pairs are registered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidates {
    /// The scans are an ordered sequence: neighbours are odometry edges.
    pub sequential: bool,
    /// Register every pair up to this many scans.
    pub all_pairs_up_to: usize,
    /// With `sequential`, past `all_pairs_up_to`: pairs at most this many scans apart.
    pub window: usize,
    /// Without `sequential`, past `all_pairs_up_to`: each scan's partners, the scans the
    /// network scores as overlapping it most.
    pub partners: usize,
}

/// Which pairs a map registers.
#[derive(Debug, Clone, PartialEq)]
pub enum Plan {
    /// These pairs, `(from, to, odometry)` with `from < to`.
    Pairs(Vec<(usize, usize, bool)>),
    /// Each scan with its this many best partners by the network's overlap score.
    Partners(usize),
}

/// How the map is made.
#[derive(Debug, Clone)]
pub struct MapOptions {
    /// How each pair is registered.
    pub register: RegisterOptions,
    pub candidates: Candidates,
    /// A loop closure further than this from the map (input units) is pruned; `None`: 5 % of
    /// the scans' radius.
    pub prune_distance: Option<f64>,
}

/// What became of a candidate pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeStatus {
    /// In the pose graph and agreeing with the map.
    Kept,
    /// In the pose graph, pruned as disagreeing with the map.
    Pruned,
    /// The registration failed (see `error`).
    Failed,
}

/// One candidate pair: `from`'s points into `to`'s frame.
#[derive(Debug, Clone, Serialize)]
pub struct EdgeReport {
    pub from: usize,
    pub to: usize,
    pub odometry: bool,
    pub status: EdgeStatus,
    /// The registration, row-major 4x4 (absent when it failed).
    pub transform: Option<[[f64; 4]; 4]>,
    pub confidence: Option<f64>,
    /// The confidence is below `register`'s "likely wrong" threshold (the pair still counts,
    /// at its confidence's weight).
    pub likely_wrong: Option<bool>,
    /// The line process at the final kernel, 0 to 1 (graph edges only).
    pub line: Option<f64>,
    /// The disagreement with the map's poses: degrees, input units (graph edges only).
    pub residual_deg: Option<f64>,
    pub residual_translation: Option<f64>,
    pub error: Option<String>,
}

/// Each scan's place in the map.
#[derive(Debug, Clone, Serialize)]
pub struct ScanPose {
    /// The scan's name (its path relative to the folder).
    pub file: String,
    /// Scan into its group's map frame, row-major 4x4.
    pub pose: [[f64; 4]; 4],
    /// Its group: scans joined by kept edges; group 0 holds the first scan.
    pub group: usize,
}

/// The map of a folder.
#[derive(Debug, Clone, Serialize)]
pub struct MapResult {
    pub scans: Vec<ScanPose>,
    pub edges: Vec<EdgeReport>,
    pub groups: usize,
    /// Scans that no kept edge joins to another.
    pub isolated: Vec<String>,
    /// The scans' radius (input units): a rotation's residual counts at this arm.
    pub radius: f64,
    /// The frame every scan shares, each prepared once for all its pairs (`None`: the
    /// checkpoint's scale rule frames each pair by both its clouds).
    pub frame: Option<SharedFrame>,
    pub prune_distance: f64,
    pub seconds: f64,
}

/// The pairs of `n` scans a map registers: every pair up to `all_pairs_up_to` scans; past
/// that, a sequence's pairs within its window, else each scan's best partners.
pub fn candidates(n: usize, opts: &Candidates) -> Result<Plan> {
    if n < 2 {
        bail!("a map needs at least two scans, found {n}");
    }
    if n > opts.all_pairs_up_to && !opts.sequential {
        return Ok(Plan::Partners(opts.partners.clamp(1, n - 1)));
    }
    let reach = if n <= opts.all_pairs_up_to {
        n
    } else {
        opts.window.max(1)
    };
    Ok(Plan::Pairs(
        (0..n)
            .flat_map(|i| (i + 1..n.min(i + reach + 1)).map(move |j| (i, j, opts.sequential && j == i + 1)))
            .collect(),
    ))
}

/// The median over scans of the root-mean-square distance of their points from their centroid.
pub fn scans_radius(scans: &[&[[f32; 3]]]) -> f64 {
    let mut radii: Vec<f64> = scans
        .iter()
        .filter(|s| !s.is_empty())
        .map(|s| {
            let n = s.len() as f64;
            let c: [f64; 3] = std::array::from_fn(|k| s.iter().map(|p| p[k] as f64).sum::<f64>() / n);
            let ms = s
                .iter()
                .map(|p| (0..3).map(|k| (p[k] as f64 - c[k]).powi(2)).sum::<f64>())
                .sum::<f64>()
                / n;
            ms.sqrt()
        })
        .collect();
    radii.sort_by(f64::total_cmp);
    radii.get(radii.len() / 2).copied().filter(|r| *r > 0.0).unwrap_or(1.0)
}

/// The pose graph of the confident edges, solved; scans left with no kept edge are solved
/// again without the pruned ones, so each group holds only what kept edges join.
/// The weight of a registered pair in the pose graph: the log-odds of its confidence, the
/// evidence it carries that it is right, so that the evidence of edges that agree adds up as
/// independent evidence does. Two pairs at 0.66 and 0.67 that agree on a wrong pose then weigh
/// 0.67 + 0.71, less than one pair at 0.875 (1.95), where their probabilities (1.33 against
/// 0.875) outweigh it. A pair at 0.5 or below carries none and keeps [`MIN_WEIGHT`].
pub fn edge_weight(confidence: f64) -> f64 {
    let p = confidence.clamp(1e-9, 1.0 - 1e-9);
    (p / (1.0 - p)).ln().max(MIN_WEIGHT)
}

/// The weight of a pair with no evidence for it: in the graph, but outweighed by any other.
pub const MIN_WEIGHT: f64 = 0.01;

fn optimize(n: usize, edges: &mut [EdgeReport], graph: &GraphOptions) -> Solution {
    let in_graph: Vec<usize> = (0..edges.len())
        .filter(|&k| edges[k].status == EdgeStatus::Kept)
        .collect();
    let as_edges = |ids: &[usize], edges: &[EdgeReport]| -> Vec<Edge> {
        ids.iter()
            .map(|&k| {
                let e = &edges[k];
                Edge {
                    from: e.from,
                    to: e.to,
                    measured: Rigid::from_rows4(&e.transform.expect("a registered edge")),
                    weight: edge_weight(e.confidence.unwrap_or(0.0)),
                    odometry: e.odometry,
                }
            })
            .collect()
    };
    let graph_edges = as_edges(&in_graph, edges);
    let first = solve(n, &graph_edges, graph);
    let kept: Vec<usize> = in_graph
        .iter()
        .zip(&first.kept)
        .filter(|(_, k)| **k)
        .map(|(&id, _)| id)
        .collect();
    let final_solution = if kept.len() < in_graph.len() {
        let again = solve(n, &as_edges(&kept, edges), graph);
        if again.groups() != first.groups() {
            again
        } else {
            first.clone()
        }
    } else {
        first.clone()
    };
    for (slot, &k) in in_graph.iter().enumerate() {
        let e = &mut edges[k];
        e.line = Some(first.line[slot]);
        if !first.kept[slot] {
            e.status = EdgeStatus::Pruned;
        }
        let (deg, distance) = graph_edges[slot].disagreement(&final_solution.poses);
        e.residual_deg = Some(deg);
        e.residual_translation = Some(distance);
    }
    final_solution
}

/// Maps `scans` (each a name and its points, input units): candidates, registrations, the pose
/// graph. Every scan gets a pose; the report says which edges were kept and why not.
pub fn build_map(
    grid: &ModelGrid,
    model: &RegistrationModel,
    device: &Device,
    scans: &[(&str, &[[f32; 3]])],
    opts: &MapOptions,
) -> Result<MapResult> {
    let clock = Instant::now();
    let plan = candidates(scans.len(), &opts.candidates)?;
    for (name, points) in scans {
        if points.len() < 3 {
            bail!("{name}: {} finite points, too few to register", points.len());
        }
    }
    let radius = scans_radius(&scans.iter().map(|s| s.1).collect::<Vec<_>>());
    let prune_distance = opts.prune_distance.unwrap_or(0.05 * radius);
    let (mut edges, frame) = edges::register_edges(grid, model, device, scans, plan, opts)?;
    if edges.iter().all(|e| e.status == EdgeStatus::Failed) {
        bail!(
            "no pair of scans could be registered; first: {}",
            edges[0].error.as_deref().unwrap_or("")
        );
    }
    let graph = GraphOptions {
        radius,
        prune_distance,
        iterations: 100,
        dense_up_to: superreg_geometry::pose_graph::DENSE_UP_TO,
    };
    let solution = optimize(scans.len(), &mut edges, &graph);
    let joined: Vec<bool> = (0..scans.len())
        .map(|i| {
            edges
                .iter()
                .any(|e| e.status == EdgeStatus::Kept && (e.from == i || e.to == i))
        })
        .collect();
    Ok(MapResult {
        scans: scans
            .iter()
            .zip(&solution.poses)
            .zip(&solution.group)
            .map(|((s, pose), &group)| ScanPose {
                file: s.0.to_string(),
                pose: pose.to_rows4(),
                group,
            })
            .collect(),
        edges,
        groups: solution.groups(),
        isolated: scans
            .iter()
            .zip(&joined)
            .filter(|(_, j)| !**j)
            .map(|(s, _)| s.0.to_string())
            .collect(),
        radius,
        frame,
        prune_distance,
        seconds: clock.elapsed().as_secs_f64(),
    })
}

/// A scan and its name (its path relative to the folder).
pub type NamedScan = (String, PointCloud);

/// The scans of a folder for a map: every cloud file under it (depth PNGs beside their camera
/// file included), named by their path relative to it. Unreadable files are skipped, each
/// named in the returned warnings.
pub fn read_scans(dir: &Path) -> Result<(Vec<NamedScan>, Vec<String>)> {
    if !dir.is_dir() {
        bail!("{}: not a folder", dir.display());
    }
    let mut files = Vec::new();
    superreg_data::scans::files_under(dir, &mut files).map_err(anyhow::Error::msg)?;
    let mut scans = Vec::new();
    let mut warnings = Vec::new();
    for path in files {
        let Some(format) = superreg_geometry::io::Format::from_path(&path) else {
            continue;
        };
        let name = path.strip_prefix(dir).unwrap_or(&path).display().to_string();
        match superreg_geometry::io::read_cloud(&path, Some(format)) {
            Ok(c) if c.finite_only().len() >= 3 => scans.push((name, c.finite_only())),
            Ok(c) => warnings.push(format!("{name}: {} finite points, left out", c.finite_only().len())),
            Err(e) => warnings.push(format!("{e}; left out")),
        }
    }
    if scans.len() < 2 {
        let why = warnings.first().map_or(String::new(), |w| format!(" ({w})"));
        bail!(
            "{}: a map needs at least two readable scans, found {}{why}",
            dir.display(),
            scans.len()
        );
    }
    Ok((scans, warnings))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(sequential: bool, all_pairs_up_to: usize, window: usize) -> Candidates {
        Candidates {
            sequential,
            all_pairs_up_to,
            window,
            partners: 4,
        }
    }

    /// The tests' graphs: scans about a unit across, loop closures pruned past 0.05.
    const GRAPH: GraphOptions = GraphOptions {
        radius: 1.0,
        prune_distance: 0.05,
        iterations: 100,
        dense_up_to: superreg_geometry::pose_graph::DENSE_UP_TO,
    };

    fn listed(plan: Plan) -> Vec<(usize, usize, bool)> {
        match plan {
            Plan::Pairs(p) => p,
            Plan::Partners(k) => panic!("partners ({k}), not pairs"),
        }
    }

    #[test]
    fn candidates_are_every_pair_a_window_of_a_sequence_or_partners() {
        let all = listed(candidates(4, &opts(false, 40, 3)).unwrap());
        assert_eq!(all.len(), 6);
        assert!(all.iter().all(|e| !e.2));
        let seq = listed(candidates(5, &opts(true, 3, 2)).unwrap());
        let pairs: Vec<(usize, usize, bool)> = vec![
            (0, 1, true),
            (0, 2, false),
            (1, 2, true),
            (1, 3, false),
            (2, 3, true),
            (2, 4, false),
            (3, 4, true),
        ];
        assert_eq!(seq, pairs);
        // Past the all-pairs size an unordered folder goes by partners, at most every other scan.
        assert_eq!(candidates(50, &opts(false, 40, 3)).unwrap(), Plan::Partners(4));
        assert_eq!(candidates(3, &opts(false, 2, 3)).unwrap(), Plan::Partners(2));
        assert!(
            candidates(1, &opts(false, 40, 3))
                .unwrap_err()
                .to_string()
                .contains("at least two")
        );
    }

    fn report(from: usize, to: usize, measured: Rigid, confidence: f64) -> EdgeReport {
        EdgeReport {
            from,
            to,
            odometry: false,
            status: EdgeStatus::Kept,
            transform: Some(measured.to_rows4()),
            confidence: Some(confidence),
            likely_wrong: Some(confidence < 0.5),
            line: None,
            residual_deg: None,
            residual_translation: None,
            error: None,
        }
    }

    /// Six scans at known poses, every pair registered with a little noise, one confident
    /// loop closure wrong by 60 deg, another wrong one of low confidence, one scan joined only
    /// by a pair that failed: the map comes back within 0.5 deg, both bad closures pruned, the
    /// lone scan a group of its own.
    #[test]
    fn a_synthetic_folder_with_a_wrong_loop_closure_maps_within_half_a_degree() {
        let truth: Vec<Rigid> = (0..6)
            .map(|k| {
                let mut r = Rigid::from_axis_angle([0.2, 1.0, 0.1 * k as f64], 0.4 * k as f64);
                r.translation = nalgebra::Vector3::new(0.3 * k as f64, 0.1 * (k % 2) as f64, -0.2 * k as f64);
                r
            })
            .collect();
        let relative = |i: usize, j: usize| truth[j].inverse().compose(&truth[i]);
        let mut edges = Vec::new();
        for i in 0..5 {
            for j in i + 1..5 {
                let noise = Rigid::from_axis_angle([1.0, (i + j) as f64, 0.5], 0.1f64.to_radians());
                edges.push(report(i, j, noise.compose(&relative(i, j)), 0.9));
            }
        }
        let wrong = edges.iter().position(|e| (e.from, e.to) == (1, 3)).unwrap();
        let turn = Rigid::from_axis_angle([0.0, 1.0, 0.0], 60f64.to_radians());
        edges[wrong] = report(1, 3, turn.compose(&relative(1, 3)), 0.95);
        let doubtful = edges.iter().position(|e| (e.from, e.to) == (0, 4)).unwrap();
        edges[doubtful] = report(0, 4, turn.compose(&relative(0, 4)), 0.05);
        edges.push(EdgeReport {
            status: EdgeStatus::Failed,
            transform: None,
            confidence: None,
            likely_wrong: None,
            error: Some("failed".into()),
            ..report(4, 5, Rigid::identity(), 0.9)
        });
        let s = optimize(6, &mut edges, &GRAPH);
        assert_eq!(edges[wrong].status, EdgeStatus::Pruned);
        assert_eq!(edges[doubtful].status, EdgeStatus::Pruned);
        assert_eq!(edges.iter().filter(|e| e.status == EdgeStatus::Kept).count(), 8);
        assert!(edges[wrong].residual_deg.unwrap() > 55.0);
        for i in 0..5 {
            for j in 0..5 {
                let got = s.poses[j].inverse().compose(&s.poses[i]);
                let err = relative(i, j).inverse().compose(&got);
                assert!(err.rotation_angle().to_degrees() < 0.5, "{i}-{j}");
                assert!(err.translation.norm() < 0.02, "{i}-{j}");
            }
        }
        assert_eq!(s.group, vec![0, 0, 0, 0, 0, 1]);
    }

    /// A scan joined by two pairs that agree on a pose 160 deg off (confidences 0.66 and
    /// 0.67) and by one right pair (0.875), as the bunny's back scan is: by their evidence the
    /// right pair outweighs the two, and the scan is placed by it with the two pruned.
    #[test]
    fn two_weak_pairs_that_agree_do_not_outweigh_one_confident_pair() {
        let truth: Vec<Rigid> = (0..5)
            .map(|k| {
                let mut r = Rigid::from_axis_angle([0.1, 1.0, 0.0], 0.8 * k as f64);
                r.translation = nalgebra::Vector3::new(0.2 * k as f64, 0.0, 0.1 * k as f64);
                r
            })
            .collect();
        let relative = |i: usize, j: usize| truth[j].inverse().compose(&truth[i]);
        let mut edges = Vec::new();
        for i in 0..4 {
            for j in i + 1..4 {
                edges.push(report(i, j, relative(i, j), 0.99));
            }
        }
        // Scan 4 as the two weak pairs place it: turned by 160 deg about its own centre.
        let flip = Rigid::from_axis_angle([0.0, 1.0, 0.0], 160f64.to_radians());
        let wrong_pose = truth[4].compose(&flip);
        let wrongly = |i: usize| wrong_pose.inverse().compose(&truth[i]);
        edges.push(report(0, 4, wrongly(0), 0.661));
        edges.push(report(1, 4, wrongly(1), 0.673));
        edges.push(report(3, 4, relative(3, 4), 0.875));
        let s = optimize(5, &mut edges, &GRAPH);
        let status = |from: usize| edges.iter().find(|e| (e.from, e.to) == (from, 4)).unwrap().status;
        assert_eq!(status(3), EdgeStatus::Kept);
        assert_eq!(status(0), EdgeStatus::Pruned);
        assert_eq!(status(1), EdgeStatus::Pruned);
        let placed = s.poses[4].inverse().compose(&s.poses[0]);
        let expected = relative(0, 4);
        let off = superreg_geometry::metrics::pose::rotation_error_deg(&placed, &expected);
        assert!(off < 0.5, "scan 4 placed {off:.2} deg off");
    }

    #[test]
    fn edge_weights_add_up_as_evidence() {
        assert_eq!(edge_weight(0.5), MIN_WEIGHT);
        assert_eq!(edge_weight(0.2), MIN_WEIGHT);
        assert!((edge_weight(0.875) - 7f64.ln()).abs() < 1e-12);
        assert!(edge_weight(0.661) + edge_weight(0.673) < edge_weight(0.875));
        assert!(edge_weight(1.0).is_finite() && edge_weight(1.0) > 20.0);
        assert_eq!(edge_weight(f64::NAN), MIN_WEIGHT);
    }

    #[test]
    fn the_radius_is_the_median_scans_spread() {
        let a = [[1.0f32, 0.0, 0.0], [-1.0, 0.0, 0.0]];
        let b = [[3.0f32, 0.0, 0.0], [-3.0, 0.0, 0.0]];
        let c = [[0.0f32, 2.0, 0.0], [0.0, -2.0, 0.0]];
        assert_eq!(scans_radius(&[&a, &b, &c]), 2.0);
    }

    #[test]
    fn a_folder_with_one_readable_scan_is_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("superreg-map-read-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("a.xyz"), "0 0 0\n1 0 0\n0 1 0\n1 1 1\n").unwrap();
        std::fs::write(dir.join("b.ply"), "not a ply").unwrap();
        std::fs::write(dir.join("notes.md"), "not a cloud").unwrap();
        let e = read_scans(&dir).unwrap_err().to_string();
        assert!(
            e.contains("at least two readable scans, found 1") && e.contains("b.ply"),
            "{e}"
        );
        std::fs::write(dir.join("c.xyz"), "0 0 0\n2 0 0\n0 2 0\n").unwrap();
        let (scans, warnings) = read_scans(&dir).unwrap();
        assert_eq!(
            scans.iter().map(|s| s.0.as_str()).collect::<Vec<_>>(),
            ["a.xyz", "c.xyz"]
        );
        assert_eq!(warnings.len(), 1);
        assert!(
            read_scans(&dir.join("a.xyz"))
                .unwrap_err()
                .to_string()
                .contains("not a folder")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
