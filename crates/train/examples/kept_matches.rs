//! Why the paper's top-k weighted Kabsch misses where it misses: a checkpoint's kept
//! correspondences on a split, against the ground truth (BENCHMARKS.md, "The network alone on
//! the demo"). For every pair it recomputes, on the host in f64 from the enhanced features,
//! the dual softmax's correspondences (anchored on the smaller cloud, as the head does), keeps
//! the top 15 % by each weight, and reports
//! - how far the kept targets land from where the ground truth puts their sources, and how
//!   many are the source's own nearest superpoint;
//! - the registration by the correlation's weight, by the correlation times the overlap
//!   head's probabilities, and with only the kept correspondences that are inliers (an oracle);
//! - the floor the superpoint grid sets: the weighted Kabsch on the ground truth's own nearest
//!   superpoints, all of them, a random 15 % and the best 15 %;
//! - the estimated rotation's angle against the true one, by the true angle.
//!
//! `cargo run --release -p superreg-train --example kept_matches -- CKPT CONFIG [val|test]`

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use nalgebra::Vector3;
use superreg_geometry::metrics::pose::rotation_error_deg;
use superreg_geometry::transform::Rigid;
use superreg_kernels::host::floats_f64;
use superreg_pipeline::prepare::batch;
use superreg_train::config::Config;
use superreg_train::loader::prepare;
use superreg_train::score::eval_seed;

/// A correspondence's ends, its weights and its truth.
struct Match {
    src: [f64; 3],
    tgt: [f64; 3],
    correlation: f64,
    overlap: f64,
    /// Distance between the target and the source under the ground truth.
    miss: f64,
    /// The target is the source's nearest superpoint under the ground truth.
    nearest: bool,
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

fn moved(pose: &Rigid, p: [f64; 3]) -> [f64; 3] {
    let q = pose.apply(&Vector3::new(p[0], p[1], p[2]));
    [q.x, q.y, q.z]
}

fn nearest(points: &[[f64; 3]], p: [f64; 3]) -> (usize, f64) {
    points
        .iter()
        .enumerate()
        .map(|(j, &q)| (j, distance(p, q)))
        .fold((0, f64::INFINITY), |a, e| if e.1 < a.1 { e } else { a })
}

/// Row-major softmax of `s [m, n]` along rows (`rows = true`) or columns.
fn softmax(s: &[f64], m: usize, n: usize, rows: bool) -> Vec<f64> {
    let mut out = vec![0.0; m * n];
    let (outer, inner) = if rows { (m, n) } else { (n, m) };
    let at = |o: usize, i: usize| if rows { o * n + i } else { i * n + o };
    for o in 0..outer {
        let top = (0..inner).map(|i| s[at(o, i)]).fold(f64::MIN, f64::max);
        let z: f64 = (0..inner).map(|i| (s[at(o, i)] - top).exp()).sum();
        for i in 0..inner {
            out[at(o, i)] = (s[at(o, i)] - top).exp() / z;
        }
    }
    out
}

fn kabsch(pairs: &[([f64; 3], [f64; 3], f64)]) -> Rigid {
    let a: Vec<_> = pairs.iter().map(|p| p.0).collect();
    let b: Vec<_> = pairs.iter().map(|p| p.1).collect();
    let w: Vec<_> = pairs.iter().map(|p| p.2).collect();
    superreg_geometry::weighted_kabsch(&a, &b, &w).unwrap_or_else(|_| Rigid::identity())
}

/// The top `count` of `matches` by `key`, as weighted pairs.
fn top(matches: &[Match], count: usize, key: impl Fn(&Match) -> f64) -> Vec<&Match> {
    let mut order: Vec<&Match> = matches.iter().collect();
    order.sort_by(|a, b| key(b).total_cmp(&key(a)));
    order.truncate(count);
    order
}

#[derive(Default)]
struct Tally {
    right: usize,
    rre: f64,
}

impl Tally {
    fn add(&mut self, est: &Rigid, gt: &Rigid) {
        let rre = rotation_error_deg(est, gt);
        let rte = (est.translation - gt.translation).norm();
        self.right += usize::from(rre < 10.0 && rte < 0.1);
        self.rre += rre;
    }
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(ckpt), Some(config)) = (args.get(1), args.get(2)) else {
        bail!("usage: kept_matches CKPT CONFIG [val|test]");
    };
    let test = match args.get(3).map(String::as_str) {
        None | Some("val") => false,
        Some("test") => true,
        Some(other) => bail!("the split is val or test, not {other}"),
    };
    let device = superreg_kernels::backend::inference_device();
    let mut ck = superreg_train::checkpoint::load(&PathBuf::from(ckpt), &device)?;
    ck.apply_settings(&Config::load_with(&PathBuf::from(config), &[])?)?;
    let cfg = ck.config.clone();
    let splits = cfg.splits()?;
    let dataset = if test {
        splits.test.as_ref()
    } else {
        splits.val.as_ref()
    };
    let fraction = cfg.head.filters.top_k_fraction;
    let names = [
        "correlation C (the paper's weight)",
        "C times both overlap probabilities",
        "oracle: the kept by C that land within 0.07",
        "truth's nearest superpoints, all (within 0.16)",
        "truth's nearest superpoints, every 7th",
        "truth's nearest superpoints, the closest 15 %",
    ];
    let mut tallies: Vec<Tally> = names.iter().map(|_| Tally::default()).collect();
    let edges = [0.07, 0.16, 0.25, 0.4, f64::INFINITY];
    let (mut misses, mut own, mut kept_total) = (vec![0usize; edges.len()], 0, 0);
    let mut angles = Vec::new();
    for i in 0..dataset.len() {
        let p = prepare(
            dataset,
            &[(i, eval_seed(cfg.seed, i))],
            &cfg.pyramid(),
            splits.overlap_radius,
        )
        .with_context(|| format!("pair {i}"))?;
        let o = ck.model.forward(&batch(&p.pyramids, &device));
        let gt = p.poses[0];
        let host = |v: Vec<[f32; 3]>| -> Vec<[f64; 3]> { v.iter().map(|q| q.map(f64::from)).collect() };
        let (sp, tp) = (host(o.src.host_points(0)), host(o.tgt.host_points(0)));
        let (m, n, d) = (sp.len(), tp.len(), o.src.feats.dims()[2]);
        let fx = floats_f64(o.src.feats.clone().slice([0..1, 0..m, 0..d]));
        let fy = floats_f64(o.tgt.feats.clone().slice([0..1, 0..n, 0..d]));
        let sigmoid = |t: burn::tensor::Tensor<2>, len: usize| -> Vec<f64> {
            floats_f64(t.slice([0..1, 0..len]))
                .iter()
                .map(|l| 1.0 / (1.0 + (-l).exp()))
                .collect()
        };
        let (ox, oy) = (
            sigmoid(o.src.overlap_logits.clone(), m),
            sigmoid(o.tgt.overlap_logits.clone(), n),
        );
        let scale = 1.0 / (d as f64).sqrt();
        let s: Vec<f64> = (0..m * n)
            .map(|k| scale * (0..d).map(|c| fx[(k / n) * d + c] * fy[(k % n) * d + c]).sum::<f64>())
            .collect();
        let (rows, cols) = (softmax(&s, m, n, true), softmax(&s, m, n, false));
        let dual: Vec<f64> = rows.iter().zip(&cols).map(|(r, c)| r * c).collect();
        let matches: Vec<Match> = (0..m.min(n))
            .map(|a| {
                let (si, ti) = if m <= n {
                    (
                        a,
                        (0..n)
                            .max_by(|&x, &y| dual[a * n + x].total_cmp(&dual[a * n + y]))
                            .unwrap(),
                    )
                } else {
                    (
                        (0..m)
                            .max_by(|&x, &y| dual[x * n + a].total_cmp(&dual[y * n + a]))
                            .unwrap(),
                        a,
                    )
                };
                let at = moved(&gt, sp[si]);
                let (nj, nd) = nearest(&tp, at);
                Match {
                    src: sp[si],
                    tgt: tp[ti],
                    correlation: dual[si * n + ti],
                    overlap: ox[si] * oy[ti],
                    miss: distance(at, tp[ti]),
                    nearest: nj == ti && nd < 0.16,
                }
            })
            .collect();
        let count = superreg_model::filter::top_k_count(matches.len(), fraction, cfg.head.filters.min_keep);
        let by_c = top(&matches, count, |c| c.correlation);
        for c in &by_c {
            misses[edges.iter().position(|&e| c.miss < e).unwrap()] += 1;
            own += usize::from(c.nearest);
        }
        kept_total += by_c.len();
        let weighted =
            |v: &[&Match], w: &dyn Fn(&Match) -> f64| -> Vec<_> { v.iter().map(|c| (c.src, c.tgt, w(c))).collect() };
        let inliers: Vec<&Match> = by_c.iter().copied().filter(|c| c.miss < 0.07).collect();
        let mut truth: Vec<(f64, [f64; 3], [f64; 3])> = sp
            .iter()
            .map(|&q| {
                let (j, dist) = nearest(&tp, moved(&gt, q));
                (dist, q, tp[j])
            })
            .filter(|e| e.0 < 0.16)
            .collect();
        let unit = |v: &[(f64, [f64; 3], [f64; 3])]| -> Vec<_> { v.iter().map(|e| (e.1, e.2, 1.0)).collect() };
        let every_7th: Vec<_> = truth.iter().step_by(7).copied().collect();
        let all = kabsch(&unit(&truth));
        truth.sort_by(|a, b| a.0.total_cmp(&b.0));
        truth.truncate(count);
        let estimates = [
            kabsch(&weighted(&by_c, &|c| c.correlation)),
            kabsch(&weighted(&top(&matches, count, |c| c.correlation * c.overlap), &|c| {
                c.correlation * c.overlap
            })),
            if inliers.len() >= 3 {
                kabsch(&weighted(&inliers, &|c| c.correlation))
            } else {
                Rigid::identity()
            },
            all,
            kabsch(&unit(&every_7th)),
            kabsch(&unit(&truth)),
        ];
        for (t, e) in tallies.iter_mut().zip(&estimates) {
            t.add(e, &gt);
        }
        angles.push((
            gt.rotation_angle().to_degrees(),
            estimates[0].rotation_angle().to_degrees(),
        ));
    }
    let n = dataset.len() as f64;
    println!(
        "{} pairs, the top {:.0} % of the correspondences kept\n",
        dataset.len(),
        100.0 * fraction
    );
    println!("| weighted Kabsch on | success | mean RRE (deg) |\n|---|---|---|");
    for (name, t) in names.iter().zip(&tallies) {
        println!("| {name} | {:.1} % | {:.2} |", 100.0 * t.right as f64 / n, t.rre / n);
    }
    let share = |k: usize| 100.0 * k as f64 / kept_total as f64;
    println!(
        "\nkept by C: {:.1} % the source's own nearest superpoint; landing within 0.07 {:.1} %, 0.07-0.16 {:.1} %, 0.16-0.25 {:.1} %, 0.25-0.4 {:.1} %, farther {:.1} %",
        share(own),
        share(misses[0]),
        share(misses[1]),
        share(misses[2]),
        share(misses[3]),
        share(misses[4])
    );
    println!("\n| true rotation (deg) | pairs | estimated / true angle (C) |\n|---|---|---|");
    for (lo, hi) in [(0.0, 20.0), (20.0, 40.0), (40.0, 60.0), (60.0, 90.0)] {
        let bin: Vec<_> = angles.iter().filter(|a| a.0 >= lo && a.0 < hi).collect();
        if !bin.is_empty() {
            let (t, e): (f64, f64) = bin.iter().fold((0.0, 0.0), |s, a| (s.0 + a.0, s.1 + a.1));
            println!("| {lo:.0}-{hi:.0} | {} | {:.2} |", bin.len(), e / t);
        }
    }
    Ok(())
}
