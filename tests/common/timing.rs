//! The timing helper of the bench binaries (included by path from each crate's bench).

use std::time::Instant;

/// Median wall time in milliseconds of `repeats` runs after one warm-up run.
pub fn median_ms(repeats: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..repeats)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}
