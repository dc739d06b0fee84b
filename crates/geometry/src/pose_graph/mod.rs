//! A pose graph over SE(3): the absolute pose of every scan from pairwise registrations, with
//! the wrong ones found and pruned. This is what turns "I registered my scans two at a time"
//! into one map (Choi, Zhou and Koltun's robust reconstruction; Open3D's multiway
//! registration).
//!
//! Each edge measures `Z_ij`, scan i's points into scan j's frame, with a weight (the pair's
//! confidence). Its residual at poses `T` (scan -> map) is the error `E = Z_ij^-1 T_j^-1 T_i`
//! as six numbers, `[L log(R_E), t_E]`: a rotation counted as the arc it sweeps at the
//! scene's radius `L`, so both halves are lengths. Loop closures may be wrong (a symmetric
//! room, a confident mistake), so they carry a Geman-McClure kernel `(c^2 / (c^2 + r^2))^2`,
//! the line process of Choi et al.: an edge that disagrees with the others by more than `c`
//! counts for less than a quarter and is pruned, as Open3D prunes below 0.25. Rather than
//! Open3D's fixed kernel from the first guess, the kernel is reached by graduated
//! non-convexity (Yang et al., GNC): nearly quadratic at first, so the first poses are a
//! compromise of every edge and one confident wrong edge in the spanning tree cannot pin
//! them, then narrowed step by step to `c`. A compromise can still fall into the basin of wrong
//! edges that agree with each other, so each scan is then also tried where each of its
//! disagreeing edges puts it, and moved there when that lowers the robust objective. Odometry edges (neighbours of an ordered
//! sequence) are trusted and never pruned. After pruning the kept edges are solved once more
//! by plain weighted least squares. The solver is Levenberg-Marquardt (six unknowns a scan, the
//! first scan of each group fixed) on dense normal equations up to 41 scans and on block-sparse
//! ones, solved by preconditioned conjugate gradients, past that (`normal`).

use nalgebra::{Matrix3, Rotation3, Vector3};

use crate::transform::Rigid;

pub mod normal;

pub use normal::DENSE_UP_TO;
use normal::Normal;

/// One pairwise registration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    pub from: usize,
    pub to: usize,
    /// `from`'s points into `to`'s frame.
    pub measured: Rigid,
    /// How much it counts, > 0 (the pair's confidence).
    pub weight: f64,
    /// A trusted neighbour of an ordered sequence: never robustified nor pruned.
    pub odometry: bool,
}

impl Edge {
    /// How far the measurement is from `poses` (scan -> map): the angle of the error in
    /// degrees and the length of its translation.
    pub fn disagreement(&self, poses: &[Rigid]) -> (f64, f64) {
        let err = self
            .measured
            .inverse()
            .compose(&poses[self.to].inverse().compose(&poses[self.from]));
        (err.rotation_angle().to_degrees(), err.translation.norm())
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraphOptions {
    /// The scene's radius `L`: a rotation's residual is its angle times `L`.
    pub radius: f64,
    /// `c`: a loop closure further than this from the map's poses is pruned (length units).
    pub prune_distance: f64,
    /// Levenberg-Marquardt iterations at most, a stage.
    pub iterations: usize,
    /// Unknowns (six a scan) up to which the normal equations are dense; past it by blocks,
    /// solved by conjugate gradients ([`normal`]; [`DENSE_UP_TO`] by default).
    pub dense_up_to: usize,
}

/// The optimized graph.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// Each scan into the map frame of its group (its group's first scan is the identity).
    pub poses: Vec<Rigid>,
    /// Which group each scan is in (groups numbered by their first scan, in order).
    pub group: Vec<usize>,
    /// Each edge kept (else pruned as wrong).
    pub kept: Vec<bool>,
    /// Each edge's line-process value at the narrowest kernel, 0 to 1.
    pub line: Vec<f64>,
    /// Each edge's rotation residual (degrees) and translation residual at the final poses.
    pub residual_deg: Vec<f64>,
    pub residual_translation: Vec<f64>,
}

impl Solution {
    pub fn groups(&self) -> usize {
        self.group.iter().copied().max().map_or(0, |g| g + 1)
    }
}

fn exp_so3(w: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::new(*w).matrix()
}

fn log_so3(r: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix(r).scaled_axis()
}

/// The error of edge `e` as six numbers (see the module's comment).
fn residual(e: &Edge, from: &Rigid, to: &Rigid, radius: f64) -> [f64; 6] {
    let err = e.measured.inverse().compose(&to.inverse().compose(from));
    let w = log_so3(&err.rotation) * radius;
    let t = err.translation;
    [w.x, w.y, w.z, t.x, t.y, t.z]
}

/// `pose` moved by the perturbation `d` (rotation about the map's axes, then translation).
fn perturbed(pose: &Rigid, d: &[f64]) -> Rigid {
    Rigid::new(
        exp_so3(&Vector3::new(d[0], d[1], d[2])) * pose.rotation,
        pose.translation + Vector3::new(d[3], d[4], d[5]),
    )
}

fn norm2(r: &[f64; 6]) -> f64 {
    r.iter().map(|v| v * v).sum()
}

/// Groups by union-find: scans joined by any edge share a group; numbered in scan order.
fn groups(n: usize, edges: &[Edge]) -> Vec<usize> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    for e in edges {
        let (a, b) = (root(&mut parent, e.from), root(&mut parent, e.to));
        parent[a.max(b)] = a.min(b);
    }
    let mut label = vec![usize::MAX; n];
    let mut next = 0;
    (0..n)
        .map(|i| {
            let r = root(&mut parent, i);
            if label[r] == usize::MAX {
                label[r] = next;
                next += 1;
            }
            label[r]
        })
        .collect()
}

/// First poses: a maximum-weight spanning tree from each group's first scan, odometry edges
/// first (Prim's order), the poses chained along it.
fn spanning_poses(n: usize, edges: &[Edge], group: &[usize]) -> Vec<Rigid> {
    let mut poses = vec![Rigid::identity(); n];
    let mut placed = vec![false; n];
    for start in 0..n {
        if placed[start] || group[..start].contains(&group[start]) {
            continue;
        }
        placed[start] = true;
        loop {
            // Odometry first, then the heaviest edge.
            let next = edges
                .iter()
                .filter(|e| placed[e.from] != placed[e.to])
                .max_by(|a, b| a.odometry.cmp(&b.odometry).then(a.weight.total_cmp(&b.weight)));
            let Some(e) = next else { break };
            // T_to^-1 T_from = Z: T_to = T_from Z^-1, T_from = T_to Z.
            if placed[e.from] {
                poses[e.to] = poses[e.from].compose(&e.measured.inverse());
                placed[e.to] = true;
            } else {
                poses[e.from] = poses[e.to].compose(&e.measured);
                placed[e.from] = true;
            }
        }
    }
    poses
}

/// The unknowns: six a scan, none for each group's first scan (it is the map's frame).
struct Unknowns {
    column: Vec<Option<usize>>,
    count: usize,
}

impl Unknowns {
    fn new(group: &[usize]) -> Unknowns {
        let mut seen = Vec::new();
        let mut column = Vec::with_capacity(group.len());
        let mut count = 0;
        for &g in group {
            if seen.contains(&g) {
                column.push(Some(count));
                count += 6;
            } else {
                seen.push(g);
                column.push(None);
            }
        }
        Unknowns { column, count }
    }
}

/// `sum over edges of factor_e * weight_e * |r_e|^2`.
fn cost(edges: &[Edge], factor: &[f64], poses: &[Rigid], radius: f64) -> f64 {
    edges
        .iter()
        .zip(factor)
        .map(|(e, f)| f * e.weight * norm2(&residual(e, &poses[e.from], &poses[e.to], radius)))
        .sum()
}

/// Edge `e`'s residual and the columns of its Jacobian (an unknown, the derivative of the six
/// residuals by it), by central differences in f64 (step 1e-6: the residual is smooth and of
/// order 1).
fn jacobian(e: &Edge, poses: &[Rigid], unknowns: &Unknowns, radius: f64) -> ([f64; 6], Vec<(usize, [f64; 6])>) {
    let r = residual(e, &poses[e.from], &poses[e.to], radius);
    let mut jac: Vec<(usize, [f64; 6])> = Vec::with_capacity(12);
    for (node, is_from) in [(e.from, true), (e.to, false)] {
        let Some(col) = unknowns.column[node] else { continue };
        for k in 0..6 {
            let mut d = [0.0; 6];
            let h_step = 1e-6;
            d[k] = h_step;
            let plus = perturbed(&poses[node], &d);
            d[k] = -h_step;
            let minus = perturbed(&poses[node], &d);
            let (rp, rm) = if is_from {
                (
                    residual(e, &plus, &poses[e.to], radius),
                    residual(e, &minus, &poses[e.to], radius),
                )
            } else {
                (
                    residual(e, &poses[e.from], &plus, radius),
                    residual(e, &poses[e.from], &minus, radius),
                )
            };
            jac.push((col + k, std::array::from_fn(|m| (rp[m] - rm[m]) / (2.0 * h_step))));
        }
    }
    (r, jac)
}

/// Levenberg-Marquardt on the weighted least squares with fixed per-edge factors; the normal
/// equations dense up to `opts.dense_up_to` unknowns, by blocks past it ([`normal`]).
fn least_squares(edges: &[Edge], factor: &[f64], poses: &mut [Rigid], unknowns: &Unknowns, opts: &GraphOptions) {
    if unknowns.count == 0 {
        return;
    }
    let mut lambda = 1e-4;
    let mut current = cost(edges, factor, poses, opts.radius);
    for _ in 0..opts.iterations {
        let mut eq = Normal::new(unknowns.count, unknowns.count <= opts.dense_up_to);
        for (e, &f) in edges.iter().zip(factor) {
            let s = f * e.weight;
            if s != 0.0 {
                let (r, jac) = jacobian(e, poses, unknowns, opts.radius);
                eq.add(s, &r, &jac);
            }
        }
        let mut improved = false;
        for _ in 0..10 {
            let Some(step) = eq.step(lambda) else {
                lambda *= 10.0;
                continue;
            };
            let trial: Vec<Rigid> = poses
                .iter()
                .zip(&unknowns.column)
                .map(|(p, c)| c.map_or(*p, |c| perturbed(p, &step.as_slice()[c..c + 6])))
                .collect();
            let next = cost(edges, factor, &trial, opts.radius);
            if next <= current {
                poses.copy_from_slice(&trial);
                let done = current - next <= 1e-12 * current.max(1e-30) || step.norm() < 1e-10;
                current = next;
                lambda = (lambda / 3.0).max(1e-9);
                improved = !done;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
}

/// The Geman-McClure weight of a squared residual at kernel width squared `mu`.
fn line_process(r2: f64, mu: f64) -> f64 {
    (mu / (mu + r2)).powi(2)
}

/// The Geman-McClure objective the robust solve lowers, at kernel width squared `c2`:
/// `w c2 r^2 / (c2 + r^2)` a loop closure, `w r^2` an odometry edge.
fn robust_cost(edges: &[Edge], poses: &[Rigid], opts: &GraphOptions, c2: f64) -> f64 {
    edges
        .iter()
        .map(|e| {
            let r2 = norm2(&residual(e, &poses[e.from], &poses[e.to], opts.radius));
            e.weight * if e.odometry { r2 } else { c2 * r2 / (c2 + r2) }
        })
        .sum()
}

/// Iteratively reweighted least squares at the final kernel: the robust solve from `poses`.
fn robust_solve(edges: &[Edge], poses: &mut [Rigid], unknowns: &Unknowns, opts: &GraphOptions, c2: f64) {
    for _ in 0..5 {
        let factor: Vec<f64> = edges
            .iter()
            .map(|e| {
                if e.odometry {
                    1.0
                } else {
                    line_process(norm2(&residual(e, &poses[e.from], &poses[e.to], opts.radius)), c2)
                }
            })
            .collect();
        least_squares(edges, &factor, poses, unknowns, opts);
    }
}

/// GNC's convex start is a compromise of every edge: where a scan's wrong loop closures carry
/// nearly the evidence of its right ones and agree with each other (the Stanford bunny's back
/// scan: two wrong pairs at log-odds 0.69 and 0.96, one right pair at 1.88), the compromise
/// can fall into their basin and the narrowing kernel keeps it there. So each scan is also
/// tried where each of its disagreeing loop closures puts it, refined alone against its own
/// edges; the placement with the lowest robust objective replaces it when it is lower than
/// the map's, and the whole graph is solved robustly again, until no scan moves.
fn replace_scans(edges: &[Edge], poses: &mut [Rigid], unknowns: &Unknowns, opts: &GraphOptions, c2: f64) {
    for _ in 0..poses.len() {
        let disagreeing = |p: &[Rigid], e: &Edge| {
            !e.odometry && line_process(norm2(&residual(e, &p[e.from], &p[e.to], opts.radius)), c2) < 0.25
        };
        let mut best: Option<(f64, usize, Rigid)> = None;
        for e in edges.iter().filter(|e| disagreeing(poses, e)) {
            // T_to^-1 T_from = Z: the scan moved to where the edge puts it from the other.
            for (moved, pose) in [
                (e.to, poses[e.from].compose(&e.measured.inverse())),
                (e.from, poses[e.to].compose(&e.measured)),
            ] {
                let Some(_) = unknowns.column[moved] else { continue };
                let own: Vec<Edge> = edges
                    .iter()
                    .filter(|x| x.from == moved || x.to == moved)
                    .copied()
                    .collect();
                let alone = Unknowns {
                    column: (0..poses.len()).map(|k| (k == moved).then_some(0)).collect(),
                    count: 6,
                };
                let mut trial = poses.to_vec();
                trial[moved] = pose;
                robust_solve(&own, &mut trial, &alone, opts, c2);
                let gain = robust_cost(&own, poses, opts, c2) - robust_cost(&own, &trial, opts, c2);
                if gain > 1e-9 * robust_cost(edges, poses, opts, c2) && best.as_ref().is_none_or(|b| gain > b.0) {
                    best = Some((gain, moved, trial[moved]));
                }
            }
        }
        let Some((_, moved, pose)) = best else { break };
        poses[moved] = pose;
        robust_solve(edges, poses, unknowns, opts, c2);
    }
}

/// Optimizes the graph of `n` scans: groups, first poses, the graduated robust solve, pruning
/// and the final solve of the kept edges. Edges naming a scan past `n`, or with a weight that
/// is not positive and finite, are a caller's bug.
pub fn solve(n: usize, edges: &[Edge], opts: &GraphOptions) -> Solution {
    assert!(
        edges.iter().all(|e| e.from < n && e.to < n && e.from != e.to),
        "edges join two different scans of the graph"
    );
    assert!(
        edges.iter().all(|e| e.weight > 0.0 && e.weight.is_finite()),
        "edge weights are positive"
    );
    let group = groups(n, edges);
    let unknowns = Unknowns::new(&group);
    let mut poses = spanning_poses(n, edges, &group);
    let c2 = opts.prune_distance * opts.prune_distance;
    let r2 = |poses: &[Rigid], e: &Edge| norm2(&residual(e, &poses[e.from], &poses[e.to], opts.radius));
    // GNC: from a kernel wide enough to be quadratic on every residual, down to `c`.
    let widest = edges.iter().map(|e| r2(&poses, e)).fold(0.0, f64::max);
    let mut mu = (2.0 * widest).max(c2);
    let mut factor = vec![1.0; edges.len()];
    loop {
        for (f, e) in factor.iter_mut().zip(edges) {
            *f = if e.odometry {
                1.0
            } else {
                line_process(r2(&poses, e), mu)
            };
        }
        least_squares(edges, &factor, &mut poses, &unknowns, opts);
        if mu <= c2 {
            break;
        }
        mu = (mu / 1.4).max(c2);
    }
    replace_scans(edges, &mut poses, &unknowns, opts, c2);
    let line: Vec<f64> = edges
        .iter()
        .map(|e| {
            if e.odometry {
                1.0
            } else {
                line_process(r2(&poses, e), c2)
            }
        })
        .collect();
    let kept: Vec<bool> = line.iter().map(|&l| l >= 0.25).collect();
    let factor: Vec<f64> = kept.iter().map(|&k| k as u8 as f64).collect();
    least_squares(edges, &factor, &mut poses, &unknowns, opts);
    let (residual_deg, residual_translation) = edges.iter().map(|e| e.disagreement(&poses)).unzip();
    Solution {
        poses,
        group,
        kept,
        line,
        residual_deg,
        residual_translation,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_pose(rng: &mut ChaCha8Rng, angle: f64, shift: f64) -> Rigid {
        let axis = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ];
        let mut r = Rigid::from_axis_angle(axis, rng.random_range(-angle..angle));
        r.translation = Vector3::new(
            rng.random_range(-shift..shift),
            rng.random_range(-shift..shift),
            rng.random_range(-shift..shift),
        );
        r
    }

    /// The relative pose the truth implies: `from`'s points into `to`'s frame.
    fn relative(truth: &[Rigid], from: usize, to: usize) -> Rigid {
        truth[to].inverse().compose(&truth[from])
    }

    fn edge(truth: &[Rigid], from: usize, to: usize, noise: Rigid, weight: f64) -> Edge {
        Edge {
            from,
            to,
            measured: noise.compose(&relative(truth, from, to)),
            weight,
            odometry: false,
        }
    }

    /// The largest rotation error (deg) and translation error of the relative poses.
    fn worst(truth: &[Rigid], got: &Solution) -> (f64, f64) {
        let mut w = (0.0f64, 0.0f64);
        for i in 0..truth.len() {
            for j in 0..truth.len() {
                let t = relative(truth, i, j);
                let g = got.poses[j].inverse().compose(&got.poses[i]);
                let err = t.inverse().compose(&g);
                w = (
                    w.0.max(err.rotation_angle().to_degrees()),
                    w.1.max(err.translation.norm()),
                );
            }
        }
        w
    }

    const OPTS: GraphOptions = GraphOptions {
        radius: 1.0,
        prune_distance: 0.1,
        iterations: 50,
        dense_up_to: DENSE_UP_TO,
    };

    #[test]
    fn exact_edges_give_the_exact_poses() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let truth: Vec<Rigid> = (0..5).map(|_| random_pose(&mut rng, 3.0, 2.0)).collect();
        let edges: Vec<Edge> = (0..5)
            .flat_map(|i| (i + 1..5).map(move |j| (i, j)))
            .map(|(i, j)| edge(&truth, i, j, Rigid::identity(), 1.0))
            .collect();
        let s = solve(5, &edges, &OPTS);
        let (deg, t) = worst(&truth, &s);
        assert!(deg < 1e-6 && t < 1e-6, "{deg} deg, {t}");
        assert!(s.kept.iter().all(|&k| k));
        assert_eq!(s.poses[0], Rigid::identity());
    }

    #[test]
    fn a_wrong_loop_closure_is_pruned_and_the_map_stays_within_half_a_degree() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 8;
        let truth: Vec<Rigid> = (0..n).map(|_| random_pose(&mut rng, 3.0, 3.0)).collect();
        let mut edges: Vec<Edge> = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                // Registration noise: about 0.3 deg and 1 cm.
                let noise = random_pose(&mut rng, 0.3f64.to_radians(), 0.01);
                edges.push(edge(&truth, i, j, noise, rng.random_range(0.5..1.0)));
            }
        }
        // One confident wrong closure: 2 into 6 turned by 90 degrees and moved 0.8.
        let bad = edges.iter().position(|e| (e.from, e.to) == (2, 6)).unwrap();
        let mut wrong = Rigid::from_axis_angle([0.0, 0.0, 1.0], 90f64.to_radians());
        wrong.translation = Vector3::new(0.8, 0.0, 0.0);
        edges[bad].measured = wrong.compose(&edges[bad].measured);
        edges[bad].weight = 1.0;
        let s = solve(n, &edges, &OPTS);
        assert!(!s.kept[bad], "the wrong closure is pruned (line {})", s.line[bad]);
        assert_eq!(s.kept.iter().filter(|&&k| !k).count(), 1, "only it: {:?}", s.line);
        let (deg, t) = worst(&truth, &s);
        assert!(deg < 0.5 && t < 0.05, "{deg} deg, {t}");
        assert!(s.residual_deg[bad] > 80.0);
    }

    #[test]
    fn odometry_is_never_pruned_and_unjoined_scans_are_groups_of_their_own() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let truth: Vec<Rigid> = (0..6).map(|_| random_pose(&mut rng, 1.0, 1.0)).collect();
        let mut edges: Vec<Edge> = [(0, 1), (1, 2), (3, 4)]
            .iter()
            .map(|&(i, j)| Edge {
                odometry: true,
                ..edge(&truth, i, j, Rigid::identity(), 0.5)
            })
            .collect();
        // A closure that disagrees with the odometry by 0.5: the closure goes, not the chain.
        edges.push(edge(&truth, 0, 2, Rigid::from_translation([0.5, 0.0, 0.0]), 1.0));
        let s = solve(6, &edges, &OPTS);
        assert_eq!(s.kept, vec![true, true, true, false]);
        assert_eq!(s.group, vec![0, 0, 0, 1, 1, 2]);
        assert_eq!(s.groups(), 3);
        assert_eq!(
            s.poses[3],
            Rigid::identity(),
            "each group's first scan is its map frame"
        );
        let rel = s.poses[4].inverse().compose(&s.poses[3]);
        let err = relative(&truth, 3, 4).inverse().compose(&rel);
        assert!(err.rotation_angle() < 1e-9 && err.translation.norm() < 1e-9);
    }

    #[test]
    fn two_disagreeing_edges_meet_at_their_weighted_mean() {
        // Scan 1 is 1.0 along x from scan 0 by one edge and 1.1 by another, weights 3 : 1:
        // least squares puts it at the weighted mean, 1.025 (both within the kernel).
        let edges = [0.0, 0.1].map(|dx| Edge {
            from: 1,
            to: 0,
            measured: Rigid::from_translation([1.0 + dx, 0.0, 0.0]),
            weight: if dx == 0.0 { 3.0 } else { 1.0 },
            odometry: false,
        });
        let wide = GraphOptions {
            prune_distance: 10.0,
            ..OPTS
        };
        let s = solve(2, &edges, &wide);
        assert!(
            (s.poses[1].translation.x - 1.025).abs() < 1e-9,
            "{}",
            s.poses[1].translation.x
        );
        assert!(s.poses[1].rotation_angle() < 1e-12);
    }

    /// The Stanford bunny's back scan, as `map` met it: scan 3 joined by two wrong pairs that
    /// agree with each other (turned 160 deg, evidence 0.69 and 0.96), by one right pair of
    /// more evidence (1.88) and one right pair of almost none, among confident right pairs
    /// of the other scans. GNC's convex start is a compromise of them all; the scan is placed
    /// where its right pairs say, the two wrong ones pruned.
    #[test]
    fn a_scan_goes_where_more_evidence_puts_it_though_two_wrong_pairs_agree() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 7;
        let truth: Vec<Rigid> = (0..n).map(|_| random_pose(&mut rng, 3.0, 0.5)).collect();
        let mut edges = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                if i != 3 && j != 3 {
                    let noise = random_pose(&mut rng, 0.2f64.to_radians(), 0.002);
                    edges.push(edge(&truth, i, j, noise, rng.random_range(2.0..6.0)));
                }
            }
        }
        let mut turned = Rigid::from_axis_angle([0.3, 1.0, 0.2], 160f64.to_radians());
        turned.translation = Vector3::new(0.02, -0.05, 0.01);
        // The wrong placement of scan 3 both wrong pairs agree on.
        let wrong: Vec<Rigid> = (0..n)
            .map(|k| if k == 3 { truth[3].compose(&turned) } else { truth[k] })
            .collect();
        edges.push(edge(&wrong, 0, 3, Rigid::identity(), 0.69));
        edges.push(edge(&wrong, 1, 3, Rigid::identity(), 0.96));
        edges.push(edge(&truth, 3, 4, Rigid::identity(), 1.88));
        edges.push(edge(&truth, 2, 3, Rigid::identity(), 0.01));
        let opts = GraphOptions {
            radius: 0.05,
            prune_distance: 0.01,
            iterations: 50,
            dense_up_to: DENSE_UP_TO,
        };
        let s = solve(n, &edges, &opts);
        let (deg, t) = worst(&truth, &s);
        assert!(deg < 0.5 && t < 0.01, "{deg} deg, {t}; lines {:?}", s.line);
        let pruned: Vec<(usize, usize)> = edges
            .iter()
            .zip(&s.kept)
            .filter(|(_, k)| !**k)
            .map(|(e, _)| (e.from, e.to))
            .collect();
        assert_eq!(pruned, [(0, 3), (1, 3)]);
    }

    /// A graph past the dense size solved by blocks: a ring of 60 scans with every scan joined
    /// to its next three and one wrong loop closure gives, by conjugate gradients on the
    /// block-sparse normal equations, the map the dense Cholesky gives.
    #[test]
    fn block_sparse_normal_equations_give_the_dense_map() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let n = 60;
        let truth: Vec<Rigid> = (0..n)
            .map(|k| {
                let a = k as f64 / n as f64 * std::f64::consts::TAU;
                let mut p = Rigid::from_axis_angle([0.0, 0.0, 1.0], a);
                p.translation = Vector3::new(5.0 * a.cos(), 5.0 * a.sin(), 0.1 * (3.0 * a).sin());
                p
            })
            .collect();
        let mut edges = Vec::new();
        for i in 0..n {
            for d in 1..=3 {
                let j = (i + d) % n;
                let noise = random_pose(&mut rng, 0.3f64.to_radians(), 0.01);
                edges.push(edge(&truth, i.min(j), i.max(j), noise, rng.random_range(0.5..3.0)));
            }
        }
        let bad = edges.len() / 2;
        edges[bad].measured = Rigid::from_axis_angle([1.0, 0.0, 0.0], 1.0).compose(&edges[bad].measured);
        let opts = GraphOptions {
            radius: 5.0,
            prune_distance: 0.2,
            iterations: 50,
            dense_up_to: DENSE_UP_TO,
        };
        let dense = solve(n, &edges, &opts);
        let sparse = solve(n, &edges, &GraphOptions { dense_up_to: 0, ..opts });
        assert_eq!(dense.kept, sparse.kept);
        assert!(!sparse.kept[bad]);
        for (a, b) in dense.poses.iter().zip(&sparse.poses) {
            let d = a.inverse().compose(b);
            assert!(
                d.rotation_angle() < 1e-7 && d.translation.norm() < 1e-7,
                "{} rad, {}",
                d.rotation_angle(),
                d.translation.norm()
            );
        }
        let (deg, t) = worst(&truth, &sparse);
        assert!(deg < 2.0 && t < 0.2, "{deg} deg, {t}");
    }
}
