//! Rigid KPConv kernel points: one at the centre and the rest spread by a repulsion
//! optimisation inside the unit ball, as KPConv generates its dispositions, then scaled so the
//! non-centre points sit at a mean distance of 0.66 (KPConv's ratio). Deterministic per seed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// KPConv's mean radius of the non-centre kernel points, in units of the kernel radius.
pub const MEAN_RADIUS: f64 = 0.66;

fn energy(p: &[[f64; 3]]) -> f64 {
    let mut e = 0.0;
    for i in 0..p.len() {
        for j in i + 1..p.len() {
            let d = ((0..3).map(|k| (p[i][k] - p[j][k]).powi(2)).sum::<f64>()).sqrt();
            e += 1.0 / d.max(1e-9);
        }
    }
    e
}

fn optimise(mut p: Vec<[f64; 3]>, steps: usize) -> Vec<[f64; 3]> {
    let n = p.len();
    let mut step = 0.05;
    for _ in 0..steps {
        let mut force = vec![[0.0f64; 3]; n];
        for i in 1..n {
            for j in 0..n {
                if i == j {
                    continue;
                }
                let d: [f64; 3] = std::array::from_fn(|k| p[i][k] - p[j][k]);
                let r2 = d.iter().map(|v| v * v).sum::<f64>().max(1e-12);
                let inv = 1.0 / (r2 * r2.sqrt());
                for k in 0..3 {
                    force[i][k] += d[k] * inv;
                }
            }
        }
        for i in 1..n {
            let f = force[i].iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
            for k in 0..3 {
                p[i][k] += step * force[i][k] / f;
            }
            // Stay inside the unit ball.
            let r = p[i].iter().map(|v| v * v).sum::<f64>().sqrt();
            if r > 1.0 {
                p[i] = p[i].map(|v| v / r);
            }
        }
        step *= 0.995;
    }
    p
}

/// `count` kernel points (the first at the origin) for a kernel of radius 1.
pub fn kernel_points(count: usize, seed: u64) -> Vec<[f64; 3]> {
    assert!(count >= 1, "a kernel needs at least its centre point");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut best: Option<(f64, Vec<[f64; 3]>)> = None;
    for _ in 0..8 {
        let mut p = vec![[0.0; 3]];
        while p.len() < count {
            let q = [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ];
            if q.iter().map(|v: &f64| v * v).sum::<f64>() <= 1.0 {
                p.push(q);
            }
        }
        let p = optimise(p, 400);
        let e = energy(&p);
        if best.as_ref().is_none_or(|(b, _)| e < *b) {
            best = Some((e, p));
        }
    }
    let mut p = best.expect("at least one restart").1;
    if count > 1 {
        let mean = p[1..]
            .iter()
            .map(|q| q.iter().map(|v| v * v).sum::<f64>().sqrt())
            .sum::<f64>()
            / (count - 1) as f64;
        for q in &mut p[1..] {
            *q = q.map(|v| v * MEAN_RADIUS / mean);
        }
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fifteen_well_spread_points_around_a_centre() {
        let p = kernel_points(15, 42);
        assert_eq!(p.len(), 15);
        assert_eq!(p[0], [0.0; 3]);
        let norms: Vec<f64> = p[1..]
            .iter()
            .map(|q| q.iter().map(|v| v * v).sum::<f64>().sqrt())
            .collect();
        let mean = norms.iter().sum::<f64>() / 14.0;
        assert!((mean - MEAN_RADIUS).abs() < 1e-12);
        // Repulsion pushes the outer points to a shell and apart from each other.
        assert!(norms.iter().all(|&r| r > 0.5 && r < 0.8), "{norms:?}");
        let mut min_d = f64::INFINITY;
        for i in 0..15 {
            for j in i + 1..15 {
                min_d = min_d.min((0..3).map(|k| (p[i][k] - p[j][k]).powi(2)).sum::<f64>().sqrt());
            }
        }
        assert!(min_d > 0.3, "{min_d}");
        assert_eq!(kernel_points(15, 42), p);
        assert_ne!(kernel_points(15, 43), p);
    }
}
