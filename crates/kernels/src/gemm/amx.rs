//! The bf16 product on AMX (Sapphire Rapids and later): `tdpbf16ps` multiplies a 16 x 32 bf16
//! tile by a 32 x 16 one into a 16 x 16 f32 tile, 16x the multiply-adds of an AVX-512
//! instruction. AVX-512 BF16's `vdpbf16ps` gave no speed over f32 here (it issues on one port,
//! f32 FMAs on two), so bf16 pays only through AMX.
//!
//! Rust's AMX intrinsics are unstable; the tile instructions are inline assembly, which stable
//! Rust has. Linux hands out the tile state only on request (`arch_prctl`), once per process.
//! Each task configures its thread's tiles (eight of 16 rows x 64 bytes), keeps a 32 x 32 output
//! block in four of them over the whole of `k` (2 x 2 tiles; two of `A`, two of `B` loaded per
//! 32-deep step), stores it to a scratch block and applies the epilogue with AVX-512 masks.
//! Operands are packed as the tiles load them: `A` in row-major 16 x 32 blocks, `B` in the
//! VNNI layout (row `r` of a block holds the pairs `(B[2r, j], B[2r + 1, j])`), zero-padded.

#[cfg(target_arch = "x86_64")]
use std::arch::asm;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use rayon::prelude::*;

use super::{Epilogue, Left, Out, Strided, for_each_block, to_bf16};
use crate::simd::{lane_mask, tile_masks};

/// Depth of one tile product (bf16 elements), rows of an `A` tile, columns of a `B` tile.
pub(crate) const TK: usize = 32;
pub(crate) const T: usize = 16;
/// u16 values in one packed tile (16 rows x 64 bytes).
pub(crate) const TILE: usize = T * TK;

/// Whether the CPU has AMX-BF16 and the OS granted the tile state ([`crate::cpu`]).
pub fn available() -> bool {
    crate::cpu::features().amx_bf16
}

/// Packs `b [k, n]` into column groups of 16, each `max(1, ceil(k / 32))` VNNI tiles (groups
/// rounded up to an even count, so every 32-column block has two).
pub(crate) fn pack_b(k: usize, n: usize, b: Strided) -> Vec<u16> {
    let mut packed = vec![0u16; packed_b_len(k, n)];
    fill_b(k, n, b, &mut packed);
    packed
}

/// Values [`pack_b`]'s panels take.
fn packed_b_len(k: usize, n: usize) -> usize {
    n.div_ceil(2 * T) * 2 * k.div_ceil(TK).max(1) * TILE
}

/// Writes [`pack_b`]'s panels into `packed` (zeroed, [`packed_b_len`] values).
fn fill_b(k: usize, n: usize, b: Strided, packed: &mut [u16]) {
    let kb = k.div_ceil(TK).max(1);
    #[cfg(target_arch = "x86_64")]
    if b.cols == 1 {
        // Contiguous rows: two rows of 16 values converted and interleaved per tile row.
        packed.par_chunks_mut(kb * TILE).enumerate().for_each(|(g, group)| {
            let (c0, width) = (g * T, n.saturating_sub(g * T).min(T));
            if width == 0 {
                return;
            }
            for (r2, row) in group.chunks_mut(2 * T).enumerate() {
                let (blk, r) = (r2 / T, r2 % T);
                let d = blk * TK + 2 * r;
                let line = |d: usize| (d < k).then(|| &b.data[d * b.rows + c0..d * b.rows + c0 + width]);
                // SAFETY: as in `pack_a`; each line holds `width <= 16` values, `row` 32.
                unsafe { interleave_rows(line(d), line(d + 1), row) };
            }
        });
        return;
    }
    packed.par_chunks_mut(kb * TILE).enumerate().for_each(|(g, group)| {
        for (blk, tile) in group.chunks_mut(TILE).enumerate() {
            for (r, row) in tile.chunks_mut(2 * T).enumerate() {
                for (c, pair) in row.chunks_mut(2).enumerate() {
                    let col = g * T + c;
                    for (e, v) in pair.iter_mut().enumerate() {
                        let d = blk * TK + 2 * r + e;
                        if col < n && d < k {
                            *v = to_bf16(b.at(d, col));
                        }
                    }
                }
            }
        }
    });
}

/// Packs rows `r0..r0 + 32` of `a [m, k]` into two row groups of `max(1, ceil(k / 32))` tiles.
pub(crate) fn pack_a(r0: usize, m: usize, k: usize, a: Strided, out: &mut [u16]) {
    let kb = k.div_ceil(TK).max(1);
    #[cfg(target_arch = "x86_64")]
    if a.cols == 1 {
        // Contiguous rows: 32 values at a time through `vcvtneps2bf16` (nearest even, as
        // `to_bf16`, except that it flushes subnormal inputs to zero).
        for (g, group) in out.chunks_mut(kb * TILE).enumerate() {
            for r in 0..T {
                let i = r0 + g * T + r;
                for blk in 0..kb {
                    let dst = &mut group[blk * TILE + r * TK..blk * TILE + (r + 1) * TK];
                    let (d0, width) = (blk * TK, k.saturating_sub(blk * TK).min(TK));
                    if i >= m {
                        dst.fill(0);
                    } else {
                        let src = &a.data[i * a.rows + d0..i * a.rows + d0 + width];
                        // SAFETY: AVX-512 BF16 comes with AMX-BF16 (`available`); `src` holds
                        // `width <= 32` values, `dst` 32.
                        unsafe { convert_row(src, dst) };
                    }
                }
            }
        }
        return;
    }
    for (g, group) in out.chunks_mut(kb * TILE).enumerate() {
        for (blk, tile) in group.chunks_mut(TILE).enumerate() {
            for (r, row) in tile.chunks_mut(TK).enumerate() {
                let i = r0 + g * T + r;
                for (t, v) in row.iter_mut().enumerate() {
                    let d = blk * TK + t;
                    *v = if i < m && d < k { to_bf16(a.at(i, d)) } else { 0 };
                }
            }
        }
    }
}

/// `dst[..32] = bf16(src)`, zero past `src.len() <= 32`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512vl")]
pub(crate) unsafe fn convert_row(src: &[f32], dst: &mut [u16]) {
    let n = src.len();
    let (m0, m1) = tile_masks(n);
    // SAFETY: masked loads stay within `src`; `dst` holds 32 values (64 bytes).
    unsafe {
        let lo = _mm512_maskz_loadu_ps(m0, src.as_ptr());
        let hi = _mm512_maskz_loadu_ps(m1, src.as_ptr().add(16.min(n)));
        let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
        _mm512_storeu_si512(dst.as_mut_ptr() as *mut __m512i, packed);
    }
}

/// `dst[2j] = bf16(even[j])`, `dst[2j + 1] = bf16(odd[j])` for `j < 16` (zero past the
/// lines' ends or for a missing line): one VNNI row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16,avx512vl")]
unsafe fn interleave_rows(even: Option<&[f32]>, odd: Option<&[f32]>, dst: &mut [u16]) {
    // SAFETY: masked loads stay within the lines; `dst` holds 32 values (64 bytes).
    unsafe {
        let load = |line: Option<&[f32]>| match line {
            Some(l) => _mm512_maskz_loadu_ps(lane_mask(l.len()), l.as_ptr()),
            None => _mm512_setzero_ps(),
        };
        let widen = |x: __m512| -> __m512i {
            let h: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(x));
            _mm512_cvtepu16_epi32(h)
        };
        let pairs = _mm512_or_si512(widen(load(even)), _mm512_slli_epi32::<16>(widen(load(odd))));
        _mm512_storeu_si512(dst.as_mut_ptr() as *mut __m512i, pairs);
    }
}

/// `c = a b` (then the epilogue) in bf16 with f32 accumulation.
///
/// # Panics
/// Without [`available`]; the caller (`gemm::matmul`) has checked the shapes.
#[cfg(target_arch = "x86_64")]
pub fn matmul(m: usize, n: usize, k: usize, a: Left, b: Strided, c: Out, ep: Epilogue) {
    assert!(available(), "AMX is not available");
    let kb = k.div_ceil(TK).max(1);
    // The panels go into storage this thread keeps: a fresh vector for each product was a
    // pass of zeroing and new pages.
    let (mut bp, len) = (PANELS.take(), packed_b_len(k, n));
    if bp.len() < len {
        bp = vec![0; len];
    } else {
        bp[..len].fill(0);
    }
    fill_b(k, n, b, &mut bp[..len]);
    for_each_block(
        c,
        (m, n, 2 * T),
        || (vec![0u16; 2 * kb * TILE], [0.0f32; 4 * T * T], Vec::new()),
        |(ap, scratch, buf), task, c_rows| {
            let r0 = task * 2 * T;
            let rows = (m - r0).min(2 * T);
            a.pack_rows(r0, m, k, rows, buf, |r0, m, a| pack_a(r0, m, k, a, ap));
            // SAFETY: AMX is available and granted; the packed operands hold `kb` tiles per
            // group; the scratch block is 32 x 32 f32; the epilogue writes this task's rows.
            unsafe {
                configure_tiles();
                for cb in 0..n.div_ceil(2 * T) {
                    let b0 = bp.as_ptr().add(2 * cb * kb * TILE);
                    block(
                        kb,
                        [ap.as_ptr(), ap.as_ptr().add(kb * TILE)],
                        [b0, b0.add(kb * TILE)],
                        scratch,
                    );
                    let cols = (n - cb * 2 * T).min(2 * T);
                    let at = r0 * n + cb * 2 * T;
                    epilogue(
                        scratch,
                        rows,
                        cols,
                        (c_rows.as_mut_ptr() as *mut f32).add(cb * 2 * T),
                        ep.add.map_or(std::ptr::null(), |s| s.as_ptr().add(at)),
                        n,
                        ep,
                        cb * 2 * T,
                    );
                }
                asm!("tilerelease", options(nostack));
            }
        },
    );
    PANELS.set(bp);
}

thread_local! {
    /// This thread's packed `B` storage for its next product.
    static PANELS: std::cell::Cell<Vec<u16>> = const { std::cell::Cell::new(Vec::new()) };
}

/// Eight tiles of 16 rows x 64 bytes (palette 1).
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn configure_tiles() {
    let mut cfg = [0u8; 64];
    cfg[0] = 1;
    for t in 0..8 {
        cfg[16 + 2 * t] = 64;
        cfg[48 + t] = T as u8;
    }
    // SAFETY: a valid palette-1 configuration; AMX is available (the caller's contract).
    unsafe { asm!("ldtilecfg [{}]", in(reg) cfg.as_ptr(), options(nostack)) };
}

/// The 32 x 32 block `A_g B_h` over `kb` depth tiles into `scratch` (row stride 32 floats).
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn block(kb: usize, a: [*const u16; 2], b: [*const u16; 2], scratch: &mut [f32; 4 * T * T]) {
    // SAFETY: the caller's contract; the scratch block holds 32 rows of 32.
    unsafe { block_to(kb, a, b, scratch.as_mut_ptr(), 2 * T) }
}

/// [`block`] stored at `c` with a row stride of `ldc` floats (32 rows of 32 values).
///
/// # Safety
/// As [`block`]; `c` covers 32 rows of `ldc >= 32` floats.
#[cfg(target_arch = "x86_64")]
pub(crate) unsafe fn block_to(kb: usize, a: [*const u16; 2], b: [*const u16; 2], c: *mut f32, ldc: usize) {
    const STRIDE: usize = 64;
    // SAFETY: each pointer covers `kb` packed tiles; the tiles are configured.
    unsafe {
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack)
        );
        for blk in 0..kb {
            asm!(
                "tileloadd tmm4, [{a0} + {s}*1]",
                "tileloadd tmm5, [{a1} + {s}*1]",
                "tileloadd tmm6, [{b0} + {s}*1]",
                "tileloadd tmm7, [{b1} + {s}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a[0].add(blk * TILE),
                a1 = in(reg) a[1].add(blk * TILE),
                b0 = in(reg) b[0].add(blk * TILE),
                b1 = in(reg) b[1].add(blk * TILE),
                s = in(reg) STRIDE,
                options(nostack, readonly),
            );
        }
        asm!(
            "tilestored [{c00} + {s}*1], tmm0",
            "tilestored [{c01} + {s}*1], tmm1",
            "tilestored [{c10} + {s}*1], tmm2",
            "tilestored [{c11} + {s}*1], tmm3",
            c00 = in(reg) c,
            c01 = in(reg) c.add(T),
            c10 = in(reg) c.add(T * ldc),
            c11 = in(reg) c.add(T * ldc + T),
            s = in(reg) ldc * 4,
            options(nostack),
        );
    }
}

/// `c[r, col] = scratch[r, col] (+ bias) (+ add[r, col]) (ReLU)` for the block's valid rows
/// and columns; `add` (null: none) has `c`'s strides.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn epilogue(
    scratch: &[f32; 4 * T * T],
    rows: usize,
    cols: usize,
    c: *mut f32,
    add: *const f32,
    ldc: usize,
    ep: Epilogue,
    col0: usize,
) {
    let (m0, m1) = tile_masks(cols);
    let masks = [m0, m1];
    // SAFETY: loads and stores are masked to the valid columns; rows < `rows`.
    unsafe {
        let mut bias = [_mm512_setzero_ps(); 2];
        if let Some(b) = ep.bias {
            for h in 0..2 {
                bias[h] = _mm512_maskz_loadu_ps(masks[h], b.as_ptr().add(col0 + h * T));
            }
        }
        for r in 0..rows {
            for h in 0..2 {
                let at = r * 2 * T + h * T;
                let mut v = _mm512_add_ps(_mm512_loadu_ps(scratch.as_ptr().add(at)), bias[h]);
                if !add.is_null() {
                    v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(masks[h], add.add(r * ldc + h * T)));
                }
                if ep.relu {
                    v = _mm512_max_ps(v, _mm512_setzero_ps());
                }
                _mm512_mask_storeu_ps(c.add(r * ldc + h * T), masks[h], v);
            }
        }
    }
}
