//! The register tiles on AVX-512: 12 rows x two 16-lane vectors, 24 accumulators, in f32
//! (`vfmadd`) and in bf16 pairs (AVX-512 BF16's `vdpbf16ps`, f32 accumulation), the bias,
//! sum and ReLU applied as the tile is stored (lane masks clip the last columns).

use std::arch::x86_64::*;

use super::{Bf16, Epilogue, Kernel, MR, NR, TileIn, TileOut, Tiles};

/// The AVX-512 tiles, for f32 and for bf16 pairs.
pub(super) struct Avx512;

impl<K: Accumulate> Tiles<K> for Avx512 {
    /// A 256-deep slice of a 32-column panel (32 KiB) stays in L1 across a task's tiles.
    const KC: usize = 256;

    unsafe fn run(inp: TileIn<K>, out: TileOut, ep: Epilogue, col0: usize) {
        // SAFETY: the caller's contract.
        unsafe {
            if inp.lda == 0 {
                run_tile::<K, false>(inp, out, ep, col0)
            } else {
                run_tile::<K, true>(inp, out, ep, col0)
            }
        }
    }
}

/// The multiply-adds of one packed element type into a tile's accumulators.
trait Accumulate: Kernel {
    /// `acc[r] += a[kk, r] * b[kk, 0..32]` over `kc` packed depths: `a` packed (`a[kk * MR +
    /// r]`) or, with `DIRECT`, row-major in place (`a[r * lda + kk]`).
    ///
    /// # Safety
    /// The CPU has the arithmetic; `a` holds `kc * MR` elements (packed) or `R` rows of `kc`
    /// at stride `lda` (direct), `b` `kc * NR` elements; `DIRECT` only where [`Kernel::DIRECT`].
    unsafe fn tile<const R: usize, const DIRECT: bool>(
        kc: usize,
        a: *const Self,
        lda: usize,
        b: *const Self,
        acc: &mut [[__m512; 2]; R],
    );
}

impl Accumulate for f32 {
    #[inline]
    unsafe fn tile<const R: usize, const DIRECT: bool>(
        kc: usize,
        a: *const f32,
        lda: usize,
        b: *const f32,
        acc: &mut [[__m512; 2]; R],
    ) {
        // SAFETY: the caller's contract.
        unsafe { tile_f32::<R, DIRECT>(kc, a, lda, b, acc) }
    }
}

impl Accumulate for Bf16 {
    #[inline]
    unsafe fn tile<const R: usize, const DIRECT: bool>(
        kc: usize,
        a: *const Bf16,
        _lda: usize,
        b: *const Bf16,
        acc: &mut [[__m512; 2]; R],
    ) {
        // SAFETY: the caller's contract (never `DIRECT`: `Bf16::DIRECT` is false).
        unsafe { tile_bf16::<R>(kc, a, b, acc) }
    }
}

#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile_f32<const R: usize, const DIRECT: bool>(
    kc: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    acc: &mut [[__m512; 2]; R],
) {
    let mut t = *acc;
    // SAFETY: the caller's contract.
    unsafe {
        for kk in 0..kc {
            let (b0, b1) = (_mm512_loadu_ps(b.add(kk * NR)), _mm512_loadu_ps(b.add(kk * NR + 16)));
            for (r, t) in t.iter_mut().enumerate() {
                let x = _mm512_set1_ps(*a.add(if DIRECT { r * lda + kk } else { kk * MR + r }));
                t[0] = _mm512_fmadd_ps(x, b0, t[0]);
                t[1] = _mm512_fmadd_ps(x, b1, t[1]);
            }
        }
    }
    *acc = t;
}

#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn tile_bf16<const R: usize>(kc: usize, a: *const Bf16, b: *const Bf16, acc: &mut [[__m512; 2]; R]) {
    let mut t = *acc;
    // SAFETY: the caller's contract; `Bf16` is a `u32`, and a vector of 16 of them is the
    // 32 bf16 values `vdpbf16ps` takes.
    unsafe {
        for kk in 0..kc {
            let bp = b.add(kk * NR) as *const i32;
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(bp as *const __m512i));
            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(bp.add(16) as *const __m512i));
            for (r, t) in t.iter_mut().enumerate() {
                let x: __m512bh = std::mem::transmute(_mm512_set1_epi32((*a.add(kk * MR + r)).0 as i32));
                t[0] = _mm512_dpbf16_ps(t[0], x, b0);
                t[1] = _mm512_dpbf16_ps(t[1], x, b1);
            }
        }
    }
    *acc = t;
}

#[target_feature(enable = "avx512f")]
unsafe fn run_tile<K: Accumulate, const DIRECT: bool>(inp: TileIn<K>, out: TileOut, ep: Epilogue, col0: usize) {
    // SAFETY: the caller's contract (see `Tiles::run`).
    unsafe {
        match out.rows {
            12 => tile_rows::<K, 12, DIRECT>(inp, out, ep, col0),
            11 => tile_rows::<K, 11, DIRECT>(inp, out, ep, col0),
            10 => tile_rows::<K, 10, DIRECT>(inp, out, ep, col0),
            9 => tile_rows::<K, 9, DIRECT>(inp, out, ep, col0),
            8 => tile_rows::<K, 8, DIRECT>(inp, out, ep, col0),
            7 => tile_rows::<K, 7, DIRECT>(inp, out, ep, col0),
            6 => tile_rows::<K, 6, DIRECT>(inp, out, ep, col0),
            5 => tile_rows::<K, 5, DIRECT>(inp, out, ep, col0),
            4 => tile_rows::<K, 4, DIRECT>(inp, out, ep, col0),
            3 => tile_rows::<K, 3, DIRECT>(inp, out, ep, col0),
            2 => tile_rows::<K, 2, DIRECT>(inp, out, ep, col0),
            _ => tile_rows::<K, 1, DIRECT>(inp, out, ep, col0),
        }
    }
}

#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn tile_rows<K: Accumulate, const R: usize, const DIRECT: bool>(
    TileIn { depth, a, lda, b }: TileIn<K>,
    out: TileOut,
    ep: Epilogue,
    col0: usize,
) {
    let (m0, m1) = crate::simd::tile_masks(out.cols);
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    // SAFETY: the caller's contract; every access to `c` and the bias is masked to the
    // tile's columns.
    unsafe {
        K::tile::<R, DIRECT>(depth, a, lda, b, &mut acc);
        let (bias0, bias1) = match ep.bias.filter(|_| out.last) {
            Some(bias) => (
                _mm512_maskz_loadu_ps(m0, bias.as_ptr().add(col0)),
                _mm512_maskz_loadu_ps(m1, bias.as_ptr().add(col0 + 16)),
            ),
            None => (_mm512_setzero_ps(), _mm512_setzero_ps()),
        };
        for (r, acc) in acc.iter().enumerate() {
            let dst = out.c.add(r * out.ldc);
            let (mut v0, mut v1) = (_mm512_add_ps(acc[0], bias0), _mm512_add_ps(acc[1], bias1));
            if !out.first {
                v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, dst));
                v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, dst.add(16)));
            }
            if out.last && !out.add.is_null() {
                let src = out.add.add(r * out.ldc);
                v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, src));
                v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, src.add(16)));
            }
            if out.last && ep.relu {
                v0 = _mm512_max_ps(v0, _mm512_setzero_ps());
                v1 = _mm512_max_ps(v1, _mm512_setzero_ps());
            }
            _mm512_mask_storeu_ps(dst, m0, v0);
            _mm512_mask_storeu_ps(dst.add(16), m1, v1);
        }
    }
}
