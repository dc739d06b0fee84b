//! Row kernels of the host softmax, written so that LLVM vectorises them: a branch-free
//! polynomial `exp` (libm's `expf` is scalar and took ~13 % of a ModelNet-size forward) and
//! reductions over 16 independent lanes (a plain `f32` fold cannot be reordered). On x86-64
//! they are compiled twice, for the baseline and for AVX2 + FMA, and picked at run time.

const LANES: usize = 16;

/// The mask of the first `min(n, 16)` lanes of a 16-lane vector (AVX-512's `__mmask16`), for
/// the masked loads and stores of the AVX-512 kernels' tails.
#[inline]
pub(crate) fn lane_mask(n: usize) -> u16 {
    if n >= 16 { 0xffff } else { ((1u32 << n) - 1) as u16 }
}

/// The masks of a 32-wide tile (two vectors) of which `n` columns are valid.
#[inline]
pub(crate) fn tile_masks(n: usize) -> (u16, u16) {
    (lane_mask(n), lane_mask(n.saturating_sub(16)))
}

/// `e^x` for `x <= 0` (softmax arguments once the row maximum is subtracted), within 2e-7
/// relative error of the true value down to `x = -87`, where it stops at ~1.6e-38.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    // 1.5 * 2^23: adding it rounds to an integer held in the low mantissa bits.
    const SHIFTER: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Not `max`, which would turn a NaN score into a valid weight: NaN goes through.
    let x = if x < -87.0 { -87.0 } else { x };
    let shifted = x * std::f32::consts::LOG2_E + SHIFTER;
    let n = shifted - SHIFTER;
    let k = shifted.to_bits().wrapping_sub(SHIFTER.to_bits()) as i32;
    // r in [-ln 2 / 2, ln 2 / 2]; Taylor to degree 6 leaves ~1.2e-7 there.
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits(((k + 127) as u32) << 23)
}

#[inline(always)]
fn lane_max(row: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = row.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    tail.iter().chain(&acc).copied().fold(f32::NEG_INFINITY, f32::max)
}

/// `sum(values(i) for i < n)` over 16 independent lanes (a plain fold is one chain of
/// dependent additions, ~4 cycles each).
#[inline(always)]
pub(crate) fn lane_sum(values: impl Fn(usize) -> f32, n: usize) -> f32 {
    let mut acc = [0.0f32; LANES];
    let full = n / LANES * LANES;
    for base in (0..full).step_by(LANES) {
        for (l, a) in acc.iter_mut().enumerate() {
            *a += values(base + l);
        }
    }
    (full..n).map(&values).sum::<f32>() + acc.iter().sum::<f32>()
}

#[inline(always)]
fn softmax_row_body(row: &mut [f32]) {
    let m = lane_max(row);
    row.iter_mut().for_each(|x| *x = exp_nonpositive(*x - m));
    let sum = lane_sum(|i| row[i], row.len());
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|x| *x *= inv);
}

#[inline(always)]
fn softmax_backward_body(g: &mut [f32], y: &[f32]) {
    let n = g.len().min(y.len());
    let (g, y) = (&mut g[..n], &y[..n]);
    let s = lane_sum(|i| g[i] * y[i], n);
    g.iter_mut().zip(y).for_each(|(a, &b)| *a = b * (*a - s));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn softmax_row_avx2(row: &mut [f32]) {
    softmax_row_body(row)
}

#[inline(always)]
fn row_stats_body(row: &[f32]) -> (f32, f32) {
    let m = lane_max(row);
    (m, lane_sum(|i| exp_nonpositive(row[i] - m), row.len()))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn row_stats_avx2(row: &[f32]) -> (f32, f32) {
    row_stats_body(row)
}

/// The maximum of a row and `sum(exp(x - max))`: the softmax's statistics without writing it.
pub fn row_stats(row: &[f32]) -> (f32, f32) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { row_stats_avx2(row) };
    }
    row_stats_body(row)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn softmax_backward_avx2(g: &mut [f32], y: &[f32]) {
    softmax_backward_body(g, y)
}

#[cfg(target_arch = "x86_64")]
fn has_avx2() -> bool {
    crate::cpu::features().avx2_fma
}

/// Softmax of one row in place.
pub fn softmax_row(row: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { softmax_row_avx2(row) };
    }
    softmax_row_body(row)
}

/// The softmax input gradient of one row in place: `g <- y (g - sum(g y))`.
pub fn softmax_backward_row(g: &mut [f32], y: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU has the features the function is compiled for.
        return unsafe { softmax_backward_avx2(g, y) };
    }
    softmax_backward_body(g, y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polynomial_exp_matches_f64() {
        let mut worst = 0.0f64;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let want = (x as f64).exp();
            let got = exp_nonpositive(x) as f64;
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert!(exp_nonpositive(-200.0) < 2e-38 && exp_nonpositive(-200.0) > 0.0);
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(f32::NAN).is_nan());
    }

    #[test]
    fn rows_match_f64_softmax_and_its_gradient() {
        // Odd lengths exercise the tails of the 16-lane reductions.
        for n in [1usize, 7, 16, 33, 250] {
            let x: Vec<f32> = (0..n).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.13).collect();
            let g: Vec<f32> = (0..n).map(|i| ((i * 53 % 17) as f32 - 8.0) * 0.21).collect();
            let m = x.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64));
            let e: Vec<f64> = x.iter().map(|&v| (v as f64 - m).exp()).collect();
            let z: f64 = e.iter().sum();
            let y64: Vec<f64> = e.iter().map(|v| v / z).collect();
            let s: f64 = g.iter().zip(&y64).map(|(a, b)| *a as f64 * b).sum();
            let (mx, z64) = row_stats(&x);
            assert_eq!(mx as f64, m, "n {n}: row maximum");
            assert!((z64 as f64 - z).abs() < 1e-5 * z, "n {n}: row sum");
            let mut y = x.clone();
            softmax_row(&mut y);
            let mut gx = g.clone();
            softmax_backward_row(&mut gx, &y);
            for i in 0..n {
                assert!((y[i] as f64 - y64[i]).abs() < 1e-6, "n {n} y[{i}]");
                let want = y64[i] * (g[i] as f64 - s);
                assert!((gx[i] as f64 - want).abs() < 1e-6, "n {n} grad[{i}]");
            }
        }
    }
}
