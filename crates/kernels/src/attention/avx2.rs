//! The host attention's row blocks on AVX2 + FMA, for CPUs without AVX-512: the scheme of the
//! AVX-512 blocks (`avx512`) at half the vector width. Without them such CPUs ran each block
//! as two `gemm` calls (packing a 32-deep or 32-wide product every time) and a normalised
//! softmax, a fifth of a ModelNet-size forward on a Zen 3.
//!
//! Score tiles are 6 query rows by 16 keys and output tiles 6 rows by 16 columns of the head:
//! 12 accumulators, two vectors of keys or values and one broadcast fill 15 of the 16 vector
//! registers. Keys are packed in 16-column panels (`packed`); each row's maximum is kept as
//! its scores are stored, so one pass makes the exponentials (a polynomial, as in `simd`) and
//! their sum; at inference the softmax normalisation is applied to the `dh`-wide output rather
//! than to the `len`-wide probabilities.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::packed::{Head, Rows};
#[cfg(target_arch = "x86_64")]
use crate::gemm::avx2::{lanes, load, store};

/// Query rows of a micro-tile.
const MR: usize = 6;

/// Columns of a score tile and of an output tile (two vectors), and of a key panel.
pub const TILE: usize = 16;

pub(crate) use crate::gemm::avx2::available;

/// A block of query rows attends to `head` (keys in [`TILE`]-column panels; see [`Rows`]).
///
/// # Safety
/// The CPU has AVX2 and FMA ([`available`]); every pointer covers the rows and columns named,
/// and `p` covers `rows * p_stride` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub unsafe fn block(block: Rows, head: Head) {
    let (len, q, q_stride, p_stride) = (head.len, block.q, block.q_stride, block.p_stride);
    let (scale, p) = (block.scale, block.p.as_mut_ptr());
    let mut inv = [0.0f32; MR];
    for r0 in (0..block.rows).step_by(MR) {
        let mr = MR.min(block.rows - r0);
        // SAFETY: rows r0..r0 + mr of every block are in bounds (the caller's contract).
        unsafe {
            let (qr, pr) = (q.add(r0 * q_stride), p.add(r0 * p_stride));
            // Each row's running maximum, lane by lane, kept as its scores are made.
            let mut top = [_mm256_set1_ps(f32::NEG_INFINITY); MR];
            for j in (0..len).step_by(TILE) {
                let tile = ScoreTile {
                    j,
                    cols: (len - j).min(TILE),
                    p: pr,
                    p_stride,
                };
                match mr {
                    6 => scores_tile::<6>(qr, q_stride, scale, head, tile, &mut top),
                    5 => scores_tile::<5>(qr, q_stride, scale, head, tile, &mut top),
                    4 => scores_tile::<4>(qr, q_stride, scale, head, tile, &mut top),
                    3 => scores_tile::<3>(qr, q_stride, scale, head, tile, &mut top),
                    2 => scores_tile::<2>(qr, q_stride, scale, head, tile, &mut top),
                    _ => scores_tile::<1>(qr, q_stride, scale, head, tile, &mut top),
                }
            }
            for (r, inv) in inv.iter_mut().enumerate().take(mr) {
                let row = std::slice::from_raw_parts_mut(pr.add(r * p_stride), len);
                let sum = exp_sum(row, reduce::<true>(top[r]));
                // No valid keys (an empty cloud): a zero output, not 0 / 0.
                *inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
                if block.keep {
                    row.iter_mut().for_each(|x| *x *= *inv);
                    *inv = 1.0;
                }
            }
            let (o, out_stride) = (block.out.add(r0 * block.out_stride), block.out_stride);
            for c in (0..head.dh).step_by(TILE) {
                let cols = (head.dh - c).min(TILE);
                let tile = OutputTile { c, cols, inv: &inv };
                match mr {
                    6 => output_tiles::<6>(pr, p_stride, head, tile, o, out_stride),
                    5 => output_tiles::<5>(pr, p_stride, head, tile, o, out_stride),
                    4 => output_tiles::<4>(pr, p_stride, head, tile, o, out_stride),
                    3 => output_tiles::<3>(pr, p_stride, head, tile, o, out_stride),
                    2 => output_tiles::<2>(pr, p_stride, head, tile, o, out_stride),
                    _ => output_tiles::<1>(pr, p_stride, head, tile, o, out_stride),
                }
            }
        }
    }
}

/// Where a score tile goes: keys `j..j + cols` (`cols <= 16`) of rows at `p` (row stride
/// `p_stride`).
#[derive(Clone, Copy)]
struct ScoreTile {
    j: usize,
    cols: usize,
    p: *mut f32,
    p_stride: usize,
}

/// `p[r, j..j + cols] = scale * q[r, :dh] . k[j..j + cols, :dh]` for `R` rows, and `top[r]`
/// raised to them lane by lane (the panel's zero padding makes the loads safe; the padded
/// keys' scores are neither stored nor counted).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn scores_tile<const R: usize>(
    q: *const f32,
    q_stride: usize,
    scale: f32,
    head: Head,
    ScoreTile { j, cols, p, p_stride }: ScoreTile,
    top: &mut [__m256; MR],
) {
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    // SAFETY: the caller's contract covers rows `..R` and the panel of keys `j..j + 16`;
    // stores are clipped to the valid columns.
    unsafe {
        let panel = head.kt.add(j / TILE * head.dh * TILE);
        for c in 0..head.dh {
            let (k0, k1) = (
                _mm256_loadu_ps(panel.add(c * TILE)),
                _mm256_loadu_ps(panel.add(c * TILE + 8)),
            );
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_broadcast_ss(&*q.add(r * q_stride + c));
                acc[0] = _mm256_fmadd_ps(x, k0, acc[0]);
                acc[1] = _mm256_fmadd_ps(x, k1, acc[1]);
            }
        }
        let (n0, n1) = (cols.min(8), cols.saturating_sub(8));
        let (m0, m1) = (lanes(n0), lanes(n1));
        let (s, low) = (_mm256_set1_ps(scale), _mm256_set1_ps(f32::NEG_INFINITY));
        for ((r, acc), top) in acc.iter().enumerate().zip(top.iter_mut()) {
            let (v0, v1) = (_mm256_mul_ps(acc[0], s), _mm256_mul_ps(acc[1], s));
            let dst = p.add(r * p_stride + j);
            store(dst, n0, m0, v0);
            store(dst.wrapping_add(8), n1, m1, v1);
            let (c0, c1) = if cols == TILE {
                (v0, v1)
            } else {
                let keep = |v, m| _mm256_blendv_ps(low, v, _mm256_castsi256_ps(m));
                (keep(v0, m0), keep(v1, m1))
            };
            *top = _mm256_max_ps(*top, _mm256_max_ps(c0, c1));
        }
    }
}

/// Replaces `row` by `exp(row - top)` and returns its sum (0 when empty).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn exp_sum(row: &mut [f32], top: f32) -> f32 {
    let (n, ptr, shift) = (row.len(), row.as_mut_ptr(), _mm256_set1_ps(top));
    let mut sum = _mm256_setzero_ps();
    // SAFETY: full vectors below `n`, the tail under a mask of its lanes.
    unsafe {
        let full = n / 8 * 8;
        for i in (0..full).step_by(8) {
            let e = exp256(_mm256_sub_ps(_mm256_loadu_ps(ptr.add(i)), shift));
            _mm256_storeu_ps(ptr.add(i), e);
            sum = _mm256_add_ps(sum, e);
        }
        if full < n {
            let m = lanes(n - full);
            let e = exp256(_mm256_sub_ps(_mm256_maskload_ps(ptr.add(full), m), shift));
            let e = _mm256_and_ps(e, _mm256_castsi256_ps(m));
            _mm256_maskstore_ps(ptr.add(full), m, e);
            sum = _mm256_add_ps(sum, e);
        }
    }
    reduce::<false>(sum)
}

/// The eight lanes of `v` folded: their maximum (`MAX`) or their sum.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn reduce<const MAX: bool>(v: __m256) -> f32 {
    // SSE, the x86-64 baseline.
    let op = |a, b| if MAX { _mm_max_ps(a, b) } else { _mm_add_ps(a, b) };
    let h = op(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let h = op(h, _mm_movehl_ps(h, h));
    _mm_cvtss_f32(op(h, _mm_shuffle_ps::<1>(h, h)))
}

/// `e^x` of 8 lanes for `x <= 0`: `2^n p(r)` with `n = round(x log2 e)`, `r = x - n ln 2`
/// (Cody-Waite split) and the degree-6 Taylor polynomial, within ~2e-7 relative error; `x`
/// stops at -87 (`e^-87 ~ 1.6e-38`, so `2^n` stays a normal number) and NaN goes through.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
fn exp256(x: __m256) -> __m256 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // `max` takes its second operand when one is NaN.
    let x = _mm256_max_ps(_mm256_set1_ps(-87.0), x);
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_HI), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(LN2_LO), r);
    let mut p = _mm256_set1_ps(1.0 / 720.0);
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
    }
    let bits = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
    _mm256_mul_ps(p, _mm256_castsi256_ps(bits))
}

/// Which columns of the head an output tile computes, and the rows' normalisations.
#[derive(Clone, Copy)]
struct OutputTile<'a> {
    c: usize,
    /// `<= 16`; all 16 when `FULL`.
    cols: usize,
    inv: &'a [f32; MR],
}

/// [`output_tile`], with unmasked loads where the tile is 16 columns wide.
///
/// # Safety
/// As for [`output_tile`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn output_tiles<const R: usize>(
    p: *const f32,
    p_stride: usize,
    head: Head,
    tile: OutputTile,
    out: *mut f32,
    out_stride: usize,
) {
    // SAFETY: the caller's contract.
    unsafe {
        if tile.cols == TILE {
            output_tile::<R, true>(p, p_stride, head, tile, out, out_stride)
        } else {
            output_tile::<R, false>(p, p_stride, head, tile, out, out_stride)
        }
    }
}

/// `out[r, c..c + cols] = inv[r] * p[r, :len] v[:len, c..c + cols]` for `R` rows; `FULL`
/// tiles (16 columns) load the values unmasked.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn output_tile<const R: usize, const FULL: bool>(
    p: *const f32,
    p_stride: usize,
    head: Head,
    OutputTile { c, cols, inv }: OutputTile,
    out: *mut f32,
    out_stride: usize,
) {
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    let (n0, n1) = if FULL {
        (8, 8)
    } else {
        (cols.min(8), cols.saturating_sub(8))
    };
    let (m0, m1) = (lanes(n0), lanes(n1));
    // SAFETY: the caller's contract covers rows `..R`, keys `..len` and the tile's columns;
    // loads and stores are clipped to them.
    unsafe {
        for j in 0..head.len {
            let vrow = head.v.add(j * head.dh + c);
            let (v0, v1) = if FULL {
                (_mm256_loadu_ps(vrow), _mm256_loadu_ps(vrow.add(8)))
            } else {
                (load(vrow, n0, m0), load(vrow.wrapping_add(8), n1, m1))
            };
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm256_broadcast_ss(&*p.add(r * p_stride + j));
                acc[0] = _mm256_fmadd_ps(x, v0, acc[0]);
                acc[1] = _mm256_fmadd_ps(x, v1, acc[1]);
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            let s = _mm256_set1_ps(inv[r]);
            let dst = out.add(r * out_stride + c);
            store(dst, n0, m0, _mm256_mul_ps(acc[0], s));
            store(dst.wrapping_add(8), n1, m1, _mm256_mul_ps(acc[1], s));
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    /// The exponential against f64 on `[-100, 0]` and at its edges; a row's sum and
    /// exponentials with a masked tail.
    #[test]
    fn exponentials_match_f64() {
        if !available() {
            eprintln!("no AVX2 + FMA on this CPU: skipped");
            return;
        }
        let xs: Vec<f32> = (0..100_008).map(|i| -(i as f32) * 1e-3).collect();
        let mut worst = 0.0f64;
        for c in xs.chunks_exact(8) {
            let mut e = [0.0f32; 8];
            // SAFETY: AVX2 + FMA checked above; 8 values in and out.
            unsafe { _mm256_storeu_ps(e.as_mut_ptr(), exp256(_mm256_loadu_ps(c.as_ptr()))) };
            for (&x, &y) in c.iter().zip(&e) {
                let want = (x as f64).exp();
                let err = if x >= -87.0 {
                    (y as f64 - want).abs() / want
                } else {
                    (y > 2e-38) as u8 as f64
                };
                worst = worst.max(err);
            }
        }
        assert!(worst < 3e-7, "relative error {worst}");
        let edges = [0.0, f32::NAN, f32::NEG_INFINITY, -1e30, 0.0, 0.0, 0.0, 0.0];
        let mut e = [0.0f32; 8];
        // SAFETY: as above.
        unsafe { _mm256_storeu_ps(e.as_mut_ptr(), exp256(_mm256_loadu_ps(edges.as_ptr()))) };
        assert!(e[0] == 1.0 && e[1].is_nan() && e[2] > 0.0 && e[2] < 2e-38 && e[3] < 2e-38);
        for n in [0usize, 5, 8, 21] {
            let row: Vec<f32> = (0..n).map(|i| (i % 7) as f32 * 0.9 - 3.0).collect();
            let top = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut got = row.clone();
            // SAFETY: AVX2 + FMA checked above.
            let sum = unsafe { exp_sum(&mut got, top) };
            let want: Vec<f64> = row.iter().map(|&x| (x as f64 - top as f64).exp()).collect();
            let err = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0.0, f64::max);
            assert!(
                err < 1e-6 && (sum as f64 - want.iter().sum::<f64>()).abs() < 1e-5,
                "n {n}"
            );
        }
    }
}
