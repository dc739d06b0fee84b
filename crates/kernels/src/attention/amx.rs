//! The host attention's row blocks in bf16 on AMX (inference only): both products of a head
//! are tile products (`ops::gemm::amx`), the softmax between them stays f32 on AVX-512.
//!
//! Per (pair, head) the keys are packed once as the `B` of `Q K^T` (VNNI tiles of `K^T`) and
//! the values as the `B` of `P V`. A task takes 32 query rows: their raw scores (32 x len,
//! f32, stored by the tiles into the rows), then per row one pass for the scaled exponentials,
//! their sum and their bf16 rounding, written straight into the `A` tiles of `P V`, and the
//! output scaled by the inverse sums. Heads must be a multiple of 32 wide (one
//! tile depth); other widths use the f32 kernels.

#[cfg(target_arch = "x86_64")]
use super::avx512::exp_to_tiles;
use crate::gemm::Strided;
use crate::gemm::amx::{T, TILE, TK, pack_b};
#[cfg(target_arch = "x86_64")]
use crate::gemm::amx::{block, block_to, configure_tiles, convert_row, pack_a};

/// Rows of queries per task (two tiles).
pub const ROWS: usize = 2 * 16;

/// Whether these kernels run here and take heads `dh` wide.
pub fn available(dh: usize) -> bool {
    dh > 0 && dh.is_multiple_of(32) && crate::gemm::amx::available()
}

/// One head's keys and values, packed as the tiles load them.
pub struct PackedHead {
    keys: Vec<u16>,
    values: Vec<u16>,
    dh: usize,
    len: usize,
}

/// Packs the `len` keys and values of one head (row `j` at `j * stride`, `dh` columns).
pub fn pack_head(k: &[f32], v: &[f32], stride: usize, dh: usize, len: usize) -> PackedHead {
    if len == 0 {
        return PackedHead {
            keys: Vec::new(),
            values: Vec::new(),
            dh,
            len,
        };
    }
    let vs = Strided {
        data: v,
        rows: stride,
        cols: 1,
    };
    PackedHead {
        keys: pack_keys(k, stride, dh, len),
        values: pack_b(len, dh, vs),
        dh,
        len,
    }
}

/// `K^T [dh, len]` as `pack_b` lays it out (16-key groups of VNNI tiles, an even number of
/// groups), from contiguous key rows: a VNNI row of `K^T` holds, for each of 16 keys, the pair
/// of adjacent columns `(2r, 2r + 1)` of that key's row, so each row is converted once and its
/// pairs scattered down the tile.
fn pack_keys(k: &[f32], stride: usize, dh: usize, len: usize) -> Vec<u16> {
    let db = dh / TK;
    let mut out = vec![0u16; len.div_ceil(2 * T) * 2 * db * TILE];
    let mut row = [0u16; TK];
    for j in 0..len {
        let (g, jj) = (j / T, j % T);
        for b in 0..db {
            let src = &k[j * stride + b * TK..j * stride + (b + 1) * TK];
            #[cfg(target_arch = "x86_64")]
            // SAFETY: AMX-BF16 CPUs have AVX-512 BF16 (`available`); 32 values each way.
            unsafe {
                convert_row(src, &mut row)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let _ = src;
            let tile = &mut out[(g * db + b) * TILE..(g * db + b + 1) * TILE];
            for r in 0..T {
                tile[(r * T + jj) * 2] = row[2 * r];
                tile[(r * T + jj) * 2 + 1] = row[2 * r + 1];
            }
        }
    }
    out
}

/// A task's buffers: scores `[32, len]`, the query and probability tiles, an output block.
#[derive(Default)]
pub struct Scratch {
    scores: Vec<f32>,
    queries: Vec<u16>,
    probs: Vec<u16>,
    block: Vec<f32>,
}

/// Rows `0..rows` (at most [`ROWS`]) of `q` (row stride `q_stride`, the head's columns)
/// attend to `head`; the outputs go to `out` (row stride `out_stride`).
///
/// # Safety
/// [`available`] holds for the head's width; `out` covers `rows` rows of `dh` values.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn attend(
    q: &[f32],
    q_stride: usize,
    rows: usize,
    scale: f32,
    head: &PackedHead,
    s: &mut Scratch,
    out: *mut f32,
    out_stride: usize,
) {
    let (dh, len) = (head.dh, head.len);
    if len == 0 {
        // No keys: a zero output (as the f32 kernels give).
        for r in 0..rows {
            // SAFETY: `out` covers `rows` rows of `dh` values (the caller's contract).
            unsafe { std::slice::from_raw_parts_mut(out.add(r * out_stride), dh).fill(0.0) };
        }
        return;
    }
    let (db, kb) = (dh / TK, len.div_ceil(TK));
    let stride = kb * TK;
    s.scores.resize(ROWS * stride, 0.0);
    s.queries.resize(2 * db * TILE, 0);
    s.probs.resize(2 * kb * TILE, 0);
    s.block.resize(4 * T * T, 0.0);
    pack_a(
        0,
        rows,
        dh,
        Strided {
            data: q,
            rows: q_stride,
            cols: 1,
        },
        &mut s.queries,
    );
    let block_out: &mut [f32; 4 * T * T] = (&mut s.block[..]).try_into().expect("a 32 x 32 block");
    let mut inv = [0.0f32; ROWS];
    // SAFETY: AMX is granted (the caller's contract); every packed operand holds the tiles
    // `block` reads: queries 2 x db, keys 2 groups per 32 keys x db, probabilities 2 x kb,
    // values 2 groups x kb.
    unsafe {
        configure_tiles();
        let (qa, pa) = ([0, db * TILE], [0, kb * TILE]);
        // Raw scores straight from the tiles into their rows (the scale goes into the
        // exponentials), then per row one pass to the probabilities' A tiles.
        for j in 0..kb {
            let kt = head.keys.as_ptr().add(2 * j * db * TILE);
            let a = qa.map(|o| s.queries.as_ptr().add(o));
            block_to(
                db,
                a,
                [kt, kt.add(db * TILE)],
                s.scores.as_mut_ptr().add(j * TK),
                stride,
            );
        }
        for (r, inv) in inv.iter_mut().enumerate().take(rows) {
            let (g, rr) = (r / T, r % T);
            let dst = s.probs.as_mut_ptr().add(g * kb * TILE + rr * TK);
            let sum = exp_to_tiles(&s.scores[r * stride..r * stride + len], scale, dst, TILE);
            *inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
        }
        for c in 0..dh / TK {
            let vb = head.values.as_ptr().add(2 * c * kb * TILE);
            let a = pa.map(|o| s.probs.as_ptr().add(o));
            block(kb, a, [vb, vb.add(kb * TILE)], block_out);
            for (r, inv) in inv.iter().enumerate().take(rows) {
                let dst = out.add(r * out_stride + c * TK);
                for (i, &x) in block_out[r * TK..(r + 1) * TK].iter().enumerate() {
                    *dst.add(i) = x * inv;
                }
            }
        }
        std::arch::asm!("tilerelease", options(nostack));
    }
}
