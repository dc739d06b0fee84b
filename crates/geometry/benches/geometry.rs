//! `cargo bench -p superreg-geometry`: voxel subsampling and capped radius search, the two
//! hot spots of KPConv preprocessing, and the pose graph of a large map with its normal
//! equations dense and by blocks. Prints the median of repeated runs.

use std::hint::black_box;
#[path = "../../../tests/common/timing.rs"]
mod timing;

use timing::median_ms;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_geometry::neighbors::KdIndex;
use superreg_geometry::pose_graph::{Edge, GraphOptions, solve};
use superreg_geometry::transform::Rigid;
use superreg_geometry::voxel::voxel_subsample;

/// Points on a bumpy 2-D surface patch of `side` metres, like a depth-camera fragment.
fn surface(n: usize, side: f32, seed: u64) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let (x, y) = (rng.random::<f32>() * side, rng.random::<f32>() * side);
            [x, y, 0.3 * (x * 1.3).sin() * (y * 0.7).cos()]
        })
        .collect()
}

/// A ring of `n` scans 5 m across, each joined to its next three by a registration off by
/// about 0.3 deg and 1 cm, one of them turned by a radian.
fn ring(n: usize) -> Vec<Edge> {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pose = |k: usize| {
        let a = k as f64 / n as f64 * std::f64::consts::TAU;
        let mut p = Rigid::from_axis_angle([0.0, 0.0, 1.0], a);
        p.translation = nalgebra::Vector3::new(5.0 * a.cos(), 5.0 * a.sin(), 0.0);
        p
    };
    let mut edges = Vec::new();
    for i in 0..n {
        for d in 1..=3 {
            let j = (i + d) % n;
            let (a, b) = (i.min(j), i.max(j));
            let axis = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), 1.0];
            let mut noise = Rigid::from_axis_angle(axis, 0.3f64.to_radians());
            noise.translation = nalgebra::Vector3::new(0.01, -0.005, 0.0);
            let measured = noise.compose(&pose(b).inverse().compose(&pose(a)));
            edges.push(Edge {
                from: a,
                to: b,
                measured,
                weight: rng.random_range(0.5..3.0),
                odometry: false,
            });
        }
    }
    let bad = edges.len() / 2;
    edges[bad].measured = Rigid::from_axis_angle([1.0, 0.0, 0.0], 1.0).compose(&edges[bad].measured);
    edges
}

fn main() {
    let threads = rayon::current_num_threads();
    println!("rayon threads: {threads}");
    let million = surface(1_000_000, 10.0, 1);
    let mut kept = 0;
    let ms = median_ms(7, || kept = black_box(voxel_subsample(&million, 0.025)).len());
    println!("voxel_subsample 1,000,000 points at 0.025 m -> {kept} voxels: {ms:.1} ms");

    // 20k points at about the density of a 2.5 cm 3DMatch fragment; radius = 2.5 * 2.5 cm.
    let pts = surface(20_000, 3.5, 2);
    let index = KdIndex::new(&pts);
    let mut mean = 0.0;
    let ms = median_ms(15, || {
        let nb = black_box(index.radius(&pts, 0.0625, 40));
        mean = nb.counts().iter().sum::<usize>() as f64 / nb.n_queries as f64;
    });
    println!("radius search 20,000 queries in 20,000 points, r 0.0625, limit 40 (mean {mean:.1} found): {ms:.1} ms");
    let ms = median_ms(15, || {
        black_box(KdIndex::new(&pts));
    });
    println!("kd-tree build on 20,000 points: {ms:.2} ms");

    for n in [25, 50, 100, 200] {
        let edges = ring(n);
        for (how, dense_up_to) in [("dense", usize::MAX), ("by blocks", 0)] {
            let opts = GraphOptions {
                radius: 5.0,
                prune_distance: 0.2,
                iterations: 100,
                dense_up_to,
            };
            let ms = median_ms(1, || {
                black_box(solve(n, &edges, &opts));
            });
            println!(
                "pose graph of {n} scans, {} edges, normal equations {how}: {ms:.0} ms",
                edges.len()
            );
        }
    }
}
