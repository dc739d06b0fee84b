//! `cargo bench -p superreg-geometry`: voxel subsampling and capped radius search, the two
//! hot spots of KPConv preprocessing. Prints the median of repeated runs.

use std::hint::black_box;
#[path = "../../../tests/common/timing.rs"]
mod timing;

use timing::median_ms;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_geometry::neighbors::KdIndex;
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
}
