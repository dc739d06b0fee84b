//! The host attention's row blocks on AVX-512: scores, softmax and output of one head for a
//! block of query rows, with register-blocked micro-kernels instead of general matmuls.
//!
//! Why not `gemm`: on stable Rust the `gemm` crate runs its AVX2 kernels (its AVX-512 ones need
//! its nightly feature), and a head's products are thin (`dh = 32` deep for the scores, 32 wide
//! for the output), where packing and dispatch are a large share. Here a head's keys and values
//! are packed once per (pair, head) (`packed`, keys in 32-column panels) so that every tile
//! reads contiguous memory, a score tile is broadcast-multiply-adds of two key vectors, the
//! exponentials are AVX-512's `scalef` of a polynomial, and at inference the softmax
//! normalisation is applied to the `dh`-wide output rather than to the `len`-wide probabilities.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::packed::{Head, Rows};

/// Query rows of a micro-tile (12 rows x 2 vectors: 24 accumulators of the 32 registers).
const MR: usize = 12;

/// Whether the CPU runs these kernels.
pub fn available() -> bool {
    crate::cpu::features().avx512f
}

/// Columns of a score tile (two vectors).
pub const TILE: usize = 32;

/// A block of query rows attends to `head` (keys in [`TILE`]-column panels; see [`Rows`]).
///
/// # Safety
/// The CPU has AVX-512F ([`available`]); every pointer covers the rows and columns named, and
/// `p` covers `rows * p_stride` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub unsafe fn block(block: Rows, head: Head) {
    let Rows {
        q,
        q_stride,
        rows,
        scale,
        p,
        p_stride,
        keep,
        out,
        out_stride,
    } = block;
    let len = head.len;
    let p = p.as_mut_ptr();
    let mut inv = [0.0f32; MR];
    let mut r0 = 0;
    while r0 < rows {
        let mr = MR.min(rows - r0);
        // SAFETY: rows r0..r0 + mr of every block are in bounds (caller's contract).
        unsafe {
            let (qr, pr) = (q.add(r0 * q_stride), p.add(r0 * p_stride));
            let mut j = 0;
            while j < len {
                let masks = tail_masks(len - j);
                match mr {
                    12 => scores_tile::<12>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    11 => scores_tile::<11>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    10 => scores_tile::<10>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    9 => scores_tile::<9>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    8 => scores_tile::<8>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    7 => scores_tile::<7>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    6 => scores_tile::<6>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    5 => scores_tile::<5>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    4 => scores_tile::<4>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    3 => scores_tile::<3>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    2 => scores_tile::<2>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                    _ => scores_tile::<1>(qr, q_stride, scale, head, j, masks, pr, p_stride),
                }
                j += TILE;
            }
            for (r, inv) in inv.iter_mut().enumerate().take(mr) {
                let row = std::slice::from_raw_parts_mut(pr.add(r * p_stride), len);
                let sum = exp_shifted(row);
                // No valid keys (an empty cloud): a zero output, not 0 / 0.
                *inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
                if keep {
                    scale_row(row, *inv);
                    *inv = 1.0;
                }
            }
            let o = out.add(r0 * out_stride);
            let mut c = 0;
            while c < head.dh {
                let masks = tail_masks(head.dh - c);
                match mr {
                    12 => output_tile::<12>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    11 => output_tile::<11>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    10 => output_tile::<10>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    9 => output_tile::<9>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    8 => output_tile::<8>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    7 => output_tile::<7>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    6 => output_tile::<6>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    5 => output_tile::<5>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    4 => output_tile::<4>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    3 => output_tile::<3>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    2 => output_tile::<2>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                    _ => output_tile::<1>(pr, p_stride, head, c, masks, &inv, o, out_stride),
                }
                c += 32;
            }
        }
        r0 += mr;
    }
}

/// Lane masks of a 32-wide tile of which `left` columns (capped at 32) are valid.
#[cfg(target_arch = "x86_64")]
#[inline]
fn tail_masks(left: usize) -> (__mmask16, __mmask16) {
    crate::simd::tile_masks(left)
}

/// `p[r, j..j + 32] = scale * q[r, :dh] . k[j..j + 32, :dh]` for `R` rows (masked columns
/// are not stored).
#[allow(clippy::too_many_arguments)]
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn scores_tile<const R: usize>(
    q: *const f32,
    q_stride: usize,
    scale: f32,
    head: Head,
    j: usize,
    (m0, m1): (__mmask16, __mmask16),
    p: *mut f32,
    p_stride: usize,
) {
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    // SAFETY: the caller's contract covers rows `..R` and the panel of columns `j..j + 32`;
    // stores are masked to the valid columns.
    unsafe {
        let panel = head.kt.add(j / TILE * head.dh * TILE);
        for c in 0..head.dh {
            let krow = panel.add(c * TILE);
            let k0 = _mm512_loadu_ps(krow);
            let k1 = _mm512_loadu_ps(krow.add(16));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*q.add(r * q_stride + c));
                acc[0] = _mm512_fmadd_ps(x, k0, acc[0]);
                acc[1] = _mm512_fmadd_ps(x, k1, acc[1]);
            }
        }
        let s = _mm512_set1_ps(scale);
        for (r, acc) in acc.iter().enumerate() {
            let dst = p.add(r * p_stride + j);
            _mm512_mask_storeu_ps(dst, m0, _mm512_mul_ps(acc[0], s));
            _mm512_mask_storeu_ps(dst.add(16), m1, _mm512_mul_ps(acc[1], s));
        }
    }
}

/// `out[r, c..c + 32] = inv[r] * p[r, :len] v[:len, c..c + 32]` for `R` rows.
#[allow(clippy::too_many_arguments)]
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn output_tile<const R: usize>(
    p: *const f32,
    p_stride: usize,
    head: Head,
    c: usize,
    (m0, m1): (__mmask16, __mmask16),
    inv: &[f32; MR],
    out: *mut f32,
    out_stride: usize,
) {
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    // SAFETY: the caller's contract covers rows `..R`, keys `..len`, columns under the masks.
    unsafe {
        for j in 0..head.len {
            let vrow = head.v.add(j * head.dh + c);
            let v0 = _mm512_maskz_loadu_ps(m0, vrow);
            let v1 = _mm512_maskz_loadu_ps(m1, vrow.add(16));
            for (r, acc) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*p.add(r * p_stride + j));
                acc[0] = _mm512_fmadd_ps(x, v0, acc[0]);
                acc[1] = _mm512_fmadd_ps(x, v1, acc[1]);
            }
        }
        for (r, acc) in acc.iter().enumerate() {
            let s = _mm512_set1_ps(inv[r]);
            let dst = out.add(r * out_stride + c);
            _mm512_mask_storeu_ps(dst, m0, _mm512_mul_ps(acc[0], s));
            _mm512_mask_storeu_ps(dst.add(16), m1, _mm512_mul_ps(acc[1], s));
        }
    }
}

/// Replaces `row` by `exp(row - max(row))` and returns the sum (`>= 1` for a finite row).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) unsafe fn exp_shifted(row: &mut [f32]) -> f32 {
    let n = row.len();
    // SAFETY: every access is under a mask of the valid lanes.
    unsafe {
        let shift = _mm512_set1_ps(row_max(row));
        let ptr = row.as_mut_ptr();
        let mut sum = _mm512_setzero_ps();
        let mut i = 0;
        while i < n {
            let m = tail_masks(n - i).0;
            let e = exp512(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, ptr.add(i)), shift));
            _mm512_mask_storeu_ps(ptr.add(i), m, e);
            sum = _mm512_mask_add_ps(sum, m, sum, e);
            i += 16;
        }
        _mm512_reduce_add_ps(sum)
    }
}

/// `e = exp((x - max(row)) * scale)` (`scale > 0`) rounded to bf16 into `dst`, 32 values per
/// 32-column block with block `j` at `dst + j * block_stride` (zero past the row's end, as an
/// `A` tile wants), and `sum(e)` before the rounding. The softmax's f32 exponentials are never
/// stored.
///
/// # Safety
/// The CPU has AVX-512 BF16; `dst` covers `ceil(len / 32)` blocks of 32 values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512vl")]
pub(super) unsafe fn exp_to_tiles(row: &[f32], scale: f32, dst: *mut u16, block_stride: usize) -> f32 {
    let n = row.len();
    // SAFETY: loads are under masks of the valid lanes; each block store is 64 bytes inside
    // `dst`'s blocks (the caller's contract).
    unsafe {
        let scale_v = _mm512_set1_ps(scale);
        let shift = _mm512_set1_ps(row_max(row) * scale);
        let ptr = row.as_ptr();
        let mut sum = _mm512_setzero_ps();
        for (j, i) in (0..n).step_by(32).enumerate() {
            let (m0, m1) = tail_masks(n - i);
            let e = |m: __mmask16, at: usize| {
                let x = _mm512_maskz_loadu_ps(m, ptr.add(at));
                _mm512_maskz_mov_ps(m, exp512(_mm512_fmsub_ps(x, scale_v, shift)))
            };
            let (lo, hi) = (e(m0, i), e(m1, i + 16.min(n - i)));
            sum = _mm512_add_ps(sum, _mm512_add_ps(lo, hi));
            let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(dst.add(j * block_stride) as *mut __m512i, packed);
        }
        _mm512_reduce_add_ps(sum)
    }
}

/// The maximum of `row` (`-inf` when empty).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn row_max(row: &[f32]) -> f32 {
    let (n, ptr) = (row.len(), row.as_ptr());
    // SAFETY: every access is under a mask of the valid lanes.
    unsafe {
        let mut mx = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut i = 0;
        while i < n {
            let m = tail_masks(n - i).0;
            mx = _mm512_mask_max_ps(mx, m, mx, _mm512_maskz_loadu_ps(m, ptr.add(i)));
            i += 16;
        }
        _mm512_reduce_max_ps(mx)
    }
}

/// The maximum of `row` and `sum(exp(row - max))` (the softmax's statistics), unwritten.
///
/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn row_stats(row: &[f32]) -> (f32, f32) {
    let (n, ptr) = (row.len(), row.as_ptr());
    // SAFETY: every access is under a mask of the valid lanes.
    unsafe {
        let top = row_max(row);
        let shift = _mm512_set1_ps(top);
        let mut sum = _mm512_setzero_ps();
        let mut i = 0;
        while i < n {
            let m = tail_masks(n - i).0;
            let e = exp512(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, ptr.add(i)), shift));
            sum = _mm512_mask_add_ps(sum, m, sum, e);
            i += 16;
        }
        (top, _mm512_reduce_add_ps(sum))
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn scale_row(row: &mut [f32], s: f32) {
    let (n, ptr, s) = (row.len(), row.as_mut_ptr(), _mm512_set1_ps(s));
    let mut i = 0;
    // SAFETY: every access is under a mask of the valid lanes.
    unsafe {
        while i < n {
            let m = tail_masks(n - i).0;
            _mm512_mask_storeu_ps(ptr.add(i), m, _mm512_mul_ps(_mm512_maskz_loadu_ps(m, ptr.add(i)), s));
            i += 16;
        }
    }
}

/// `e^x` of 16 lanes for `x <= 0`: `2^n p(r)` with `n = round(x log2 e)`, `r = x - n ln 2`
/// (Cody-Waite split) and the degree-6 Taylor polynomial, within ~2e-7 relative error; the
/// power of two is `scalef`, which goes smoothly to 0 (no clamp) and lets NaN through.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub unsafe fn exp512(x: __m512) -> __m512 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Below -104 the result is 0 in f32; the clamp keeps -inf from becoming NaN (`max` takes
    // its second operand when one is NaN, so NaN still goes through).
    let x = _mm512_max_ps(_mm512_set1_ps(-104.0), x);
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
        x,
        _mm512_set1_ps(std::f32::consts::LOG2_E),
    ));
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
    let mut p = _mm512_set1_ps(1.0 / 720.0);
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    _mm512_scalef_ps(p, n)
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    #[test]
    fn exp512_matches_f64() {
        if !available() {
            eprintln!("no AVX-512 on this CPU: skipped");
            return;
        }
        let mut worst = 0.0f64;
        let xs: Vec<f32> = (0..=100_000).map(|i| -(i as f32) * 1e-3).collect();
        for c in xs.chunks_exact(16) {
            let mut out = [0.0f32; 16];
            // SAFETY: AVX-512F checked above; 16 values in and out.
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), exp512(_mm512_loadu_ps(c.as_ptr()))) };
            for (&x, &y) in c.iter().zip(&out) {
                let want = (x as f64).exp();
                if want > 1e-37 {
                    worst = worst.max((y as f64 - want).abs() / want);
                }
            }
        }
        assert!(worst < 3e-7, "relative error {worst}");
        let mut out = [0.0f32; 16];
        let mut special = [0.0f32; 16];
        special[1..4].copy_from_slice(&[-200.0, f32::NAN, f32::NEG_INFINITY]);
        // SAFETY: as above.
        unsafe { _mm512_storeu_ps(out.as_mut_ptr(), exp512(_mm512_loadu_ps(special.as_ptr()))) };
        assert_eq!(out[0], 1.0);
        assert!(out[1] >= 0.0 && out[1] < 1e-37);
        assert!(out[2].is_nan());
        assert!(out[3] >= 0.0 && out[3] < 1e-44);
    }
}
