//! A head's keys and values packed once per (pair, head) for the f32 row-block kernels
//! (`avx512`, `avx2`), so that every tile reads contiguous memory: keys transposed into panels
//! as wide as the kernel's score tile, values as one contiguous `[len, dh]` stream.

/// One head's packed inputs: keys in `width`-column panels `[ceil(len / width), dh, width]`
/// (zero past `len`, so a score tile's loads need no mask and walk one contiguous panel) and
/// values `[len, dh]`.
#[derive(Clone, Copy)]
pub struct Head {
    pub kt: *const f32,
    pub v: *const f32,
    pub dh: usize,
    pub len: usize,
}

/// A block of query rows of one head and where its results go: `rows` rows at `q` (row stride
/// `q_stride`, the head's `dh` columns), their scores in `p` (row stride `p_stride >= len`;
/// with `keep` it ends holding the probabilities, normalised, otherwise it is scratch) and
/// their output rows at `out` (row stride `out_stride`).
pub struct Rows<'a> {
    pub q: *const f32,
    pub q_stride: usize,
    pub rows: usize,
    pub scale: f32,
    pub p: &'a mut [f32],
    pub p_stride: usize,
    pub keep: bool,
    pub out: *mut f32,
    pub out_stride: usize,
}

/// Values one head's packed keys take: [`pack_keys`]'s panels of `width` for up to `m` keys.
pub fn packed_keys_len(m: usize, dh: usize, width: usize) -> usize {
    m.div_ceil(width) * width * dh
}

/// Packs one head's keys (`k[j * stride + c]`, `j < len`, `c < dh`) into panels of `width`
/// columns (see [`Head`]).
pub fn pack_keys(k: &[f32], stride: usize, dh: usize, len: usize, width: usize, kt: &mut [f32]) {
    kt[..packed_keys_len(len, dh, width)].fill(0.0);
    for j in 0..len {
        let (panel, lane) = (j / width * dh * width, j % width);
        for (c, &x) in k[j * stride..j * stride + dh].iter().enumerate() {
            kt[panel + c * width + lane] = x;
        }
    }
}

/// Packs one head's values (`v[j * stride + c]`) contiguously, `[len, dh]`.
pub fn pack_values(v: &[f32], stride: usize, dh: usize, len: usize, vp: &mut [f32]) {
    for j in 0..len {
        vp[j * dh..(j + 1) * dh].copy_from_slice(&v[j * stride..j * stride + dh]);
    }
}
