//! The f32 register tile on AVX2 + FMA, for CPUs without AVX-512 (AMD's Zen 1-3, Intel's
//! client cores since Alder Lake): without it their linear layers fell back to the backend's
//! matmul (`matrixmultiply`, an 8 x 8 tile that packs both operands on every call, ~40 % of a
//! ModelNet-size forward on a Zen 3) and lost the fused epilogues.
//!
//! It reads the same packed panels as the AVX-512 tile (`A` in 12-row panels or in place, `B`
//! in 32-column panels) and stores the same 12 x 32 output tile, as up to four 6 x 16
//! sub-tiles: 12 accumulators, two vectors of `B` and one broadcast of `A` fill 15 of the 16
//! vector registers. The two sub-tiles of a column half run one after the other, so that half
//! of the panel slice is read from L1 twice.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::{Epilogue, MR, NR, TileIn, TileOut, Tiles};

/// Rows of a sub-tile.
const SR: usize = 6;
/// Columns of a sub-tile (two vectors).
const SC: usize = 16;
/// Depth of a slice of `k`: a 16-column half of a panel slice (16 KiB) and six rows of `A`
/// (6 KiB) stay in a 32 KiB L1 together.
const KC: usize = 256;

/// The AVX2 + FMA tiles (f32 only).
pub(super) struct Avx2;

#[cfg(target_arch = "x86_64")]
impl Tiles<f32> for Avx2 {
    const KC: usize = KC;

    unsafe fn run(inp: TileIn<f32>, out: TileOut, ep: Epilogue, col0: usize) {
        // SAFETY: the caller's contract.
        unsafe {
            if inp.lda == 0 {
                run_tile::<false>(inp, out, ep, col0)
            } else {
                run_tile::<true>(inp, out, ep, col0)
            }
        }
    }
}

/// Whether this CPU has AVX2 and FMA.
pub(crate) fn available() -> bool {
    crate::cpu::features().avx2_fma
}

/// One 12 x 32 register tile (see `Tiles::run`): its `rows x cols` values as 6 x 16
/// sub-tiles.
///
/// # Safety
/// The CPU has AVX2 and FMA; `inp` and `out` as for `Tiles::run`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_tile<const DIRECT: bool>(inp: TileIn<f32>, out: TileOut, ep: Epilogue, col0: usize) {
    for half in 0..out.cols.div_ceil(SC) {
        let c0 = half * SC;
        for r0 in (0..out.rows).step_by(SR) {
            // SAFETY: rows `r0..r0 + SR` and columns `c0..c0 + SC` lie inside the tile (the
            // sub-tile's own `rows` / `cols` clip the last); `A`'s rows `r0..` are at `r0 *
            // lda` (in place) or `r0` within each packed depth, `B`'s columns `c0..` at `c0`.
            unsafe {
                let sub_in = TileIn {
                    depth: inp.depth,
                    a: inp.a.add(if DIRECT { r0 * inp.lda } else { r0 }),
                    lda: inp.lda,
                    b: inp.b.add(c0),
                };
                let sub_out = TileOut {
                    c: out.c.add(r0 * out.ldc + c0),
                    add: if out.add.is_null() {
                        out.add
                    } else {
                        out.add.add(r0 * out.ldc + c0)
                    },
                    rows: (out.rows - r0).min(SR),
                    cols: (out.cols - c0).min(SC),
                    ..out
                };
                match sub_out.rows {
                    6 => sub_tile::<6, DIRECT>(sub_in, sub_out, ep, col0 + c0),
                    5 => sub_tile::<5, DIRECT>(sub_in, sub_out, ep, col0 + c0),
                    4 => sub_tile::<4, DIRECT>(sub_in, sub_out, ep, col0 + c0),
                    3 => sub_tile::<3, DIRECT>(sub_in, sub_out, ep, col0 + c0),
                    2 => sub_tile::<2, DIRECT>(sub_in, sub_out, ep, col0 + c0),
                    _ => sub_tile::<1, DIRECT>(sub_in, sub_out, ep, col0 + c0),
                }
            }
        }
    }
}

/// The mask of the first `n` of 8 lanes (`n <= 8`), as `vmaskmovps` reads it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) fn lanes(n: usize) -> __m256i {
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// 8 values at `p` of which the first `n` are read (the rest zero).
///
/// # Safety
/// `p..p + min(n, 8)` is readable.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn load(p: *const f32, n: usize, mask: __m256i) -> __m256 {
    // SAFETY: the caller's contract; masked-off lanes are not accessed.
    unsafe {
        if n >= 8 {
            _mm256_loadu_ps(p)
        } else {
            _mm256_maskload_ps(p, mask)
        }
    }
}

/// Stores the first `n` lanes of `v` at `p`.
///
/// # Safety
/// `p..p + min(n, 8)` is writable.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn store(p: *mut f32, n: usize, mask: __m256i, v: __m256) {
    // SAFETY: the caller's contract; masked-off lanes are not accessed.
    unsafe {
        if n >= 8 {
            _mm256_storeu_ps(p, v)
        } else if n > 0 {
            _mm256_maskstore_ps(p, mask, v)
        }
    }
}

/// `R` rows by up to 16 columns: the multiply-adds over `inp.depth`, then the first slice's
/// overwrite or the sum into `c`, and on the last slice the bias, the residual and ReLU.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn sub_tile<const R: usize, const DIRECT: bool>(
    TileIn { depth, a, lda, b }: TileIn<f32>,
    out: TileOut,
    ep: Epilogue,
    col0: usize,
) {
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    // SAFETY: the caller's contract: `depth` depths of `R` rows of `A` and of 16 columns of
    // `B`'s panel; every access to `c`, the sum and the bias is clipped to the sub-tile.
    unsafe {
        // Each row's own pointer: one base register a row, indexed by `kk` (a running sum
        // of the row stride cost an addition a broadcast).
        let rows: [*const f32; R] = std::array::from_fn(|r| a.wrapping_add(if DIRECT { r * lda } else { r }));
        let step = if DIRECT { 1 } else { MR };
        for kk in 0..depth {
            let (b0, b1) = (_mm256_loadu_ps(b.add(kk * NR)), _mm256_loadu_ps(b.add(kk * NR + 8)));
            for (t, row) in acc.iter_mut().zip(&rows) {
                let x = _mm256_broadcast_ss(&*row.add(kk * step));
                t[0] = _mm256_fmadd_ps(x, b0, t[0]);
                t[1] = _mm256_fmadd_ps(x, b1, t[1]);
            }
        }
        let (n0, n1) = (out.cols.min(8), out.cols.saturating_sub(8));
        let (m0, m1) = (lanes(n0), lanes(n1));
        let (bias0, bias1) = match ep.bias.filter(|_| out.last) {
            Some(bias) => (
                load(bias.as_ptr().add(col0), n0, m0),
                load(bias.as_ptr().wrapping_add(col0 + 8), n1, m1),
            ),
            None => (_mm256_setzero_ps(), _mm256_setzero_ps()),
        };
        for (r, acc) in acc.iter().enumerate() {
            let dst = out.c.add(r * out.ldc);
            let (mut v0, mut v1) = (_mm256_add_ps(acc[0], bias0), _mm256_add_ps(acc[1], bias1));
            if !out.first {
                v0 = _mm256_add_ps(v0, load(dst, n0, m0));
                v1 = _mm256_add_ps(v1, load(dst.wrapping_add(8), n1, m1));
            }
            if out.last && !out.add.is_null() {
                let src = out.add.add(r * out.ldc);
                v0 = _mm256_add_ps(v0, load(src, n0, m0));
                v1 = _mm256_add_ps(v1, load(src.wrapping_add(8), n1, m1));
            }
            if out.last && ep.relu {
                v0 = _mm256_max_ps(v0, _mm256_setzero_ps());
                v1 = _mm256_max_ps(v1, _mm256_setzero_ps());
            }
            store(dst, n0, m0, v0);
            store(dst.wrapping_add(8), n1, m1, v1);
        }
    }
}
