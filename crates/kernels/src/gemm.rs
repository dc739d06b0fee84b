//! Host matrix products in f32 (AVX-512, or AVX2 + FMA on CPUs without it) and in bf16
//! (AVX-512 BF16's `vdpbf16ps` or AMX: bf16 inputs, f32 accumulation), with the bias and ReLU
//! applied as the tile is stored.
//!
//! Why our own: burn-ndarray's matmul (`matrixmultiply`) reached ~125 GFLOP/s on the
//! transformer's linear layers here, about half of the machine's f32 ceiling, and the `gemm`
//! crate's AVX-512 kernels need its nightly feature; neither has bf16 or the epilogues. The
//! scheme is the usual one: `B` is packed once into 32-column panels (zero-padded), each task
//! packs its block of 48 rows of `A` into 12-row panels (or reads them in place), and a
//! 12 x 32 register tile (24 accumulators; on AVX2 four 6 x 16 sub-tiles, `avx2`) runs over
//! 256-deep slices of `k`, so a panel slice (32 KiB) stays in L1 across the task's four tiles.
//! Rows of `A` and `B` may have any strides (a transposed operand is a stride swap), which the
//! backward passes use.
//!
//! This file is ISA-free: packing, blocking and the epilogue's contract. Each ISA's register
//! tile is a file of this folder implementing [`Tiles`] (`avx512`, `avx2`), plus its `Isa`
//! variant and its line in `matmul_on`; AMX, whose tiles are matrices in tile registers,
//! drives its own blocks (`amx`).

use std::cell::Cell;
use std::mem::MaybeUninit;

use rayon::prelude::*;

pub(crate) mod amx;
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

/// Rows of a register tile.
const MR: usize = 12;
/// Columns of a register tile and of a packed panel of `B` (two vectors).
const NR: usize = 32;
/// Tiles of rows per task.
const MB: usize = 4;

/// The arithmetic of a product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arith {
    F32,
    /// Inputs rounded to bf16 (nearest even), products accumulated in f32.
    Bf16,
}

impl Arith {
    /// Whether this CPU runs the kernels of `self`: f32 on AVX-512 or AVX2 + FMA, bf16 on
    /// AVX-512 BF16.
    pub fn available(self) -> bool {
        Isa::best(self).is_some()
    }
}

/// The instructions a product runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Isa {
    /// f32 only.
    Avx2,
    /// f32, and bf16 with AVX-512 BF16.
    Avx512,
    /// bf16 only.
    Amx,
}

impl Isa {
    /// Whether this CPU runs `arith` on `self`.
    fn runs(self, arith: Arith) -> bool {
        let f = crate::cpu::features();
        match (self, arith) {
            (Isa::Avx2, Arith::F32) => f.avx2_fma,
            (Isa::Avx512, Arith::F32) => f.avx512f,
            (Isa::Avx512, Arith::Bf16) => f.avx512bf16,
            (Isa::Amx, Arith::Bf16) => f.amx_bf16,
            (Isa::Avx2, Arith::Bf16) | (Isa::Amx, Arith::F32) => false,
        }
    }

    /// The fastest instructions this CPU has for `arith`.
    fn best(arith: Arith) -> Option<Isa> {
        [Isa::Amx, Isa::Avx512, Isa::Avx2]
            .into_iter()
            .find(|isa| isa.runs(arith))
    }
}

/// A matrix operand: element `(i, j)` is `data[i * rows + j * cols]`.
#[derive(Debug, Clone, Copy)]
pub struct Strided<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
}

impl<'a> Strided<'a> {
    /// A row-major `[_, width]` matrix.
    pub fn row_major(data: &'a [f32], width: usize) -> Self {
        Strided {
            data,
            rows: width,
            cols: 1,
        }
    }

    /// The transpose (a stride swap).
    pub fn t(self) -> Self {
        Strided {
            rows: self.cols,
            cols: self.rows,
            ..self
        }
    }

    #[inline]
    fn at(&self, i: usize, j: usize) -> f32 {
        self.data[i * self.rows + j * self.cols]
    }

    fn covers(&self, r: usize, c: usize) -> bool {
        r == 0 || c == 0 || (r - 1) * self.rows + (c - 1) * self.cols < self.data.len()
    }
}

/// The left operand: a matrix in memory, or rows made on demand, so a product can consume
/// an operand too large to keep (KPConv's aggregated neighbourhoods, `[Q, 15 C]`): each task
/// fills its block of rows into a buffer of its own and packs it from there.
#[derive(Clone, Copy)]
pub enum Left<'a> {
    Strided(Strided<'a>),
    /// `fill(r0, block)` writes rows `r0..r0 + block.len() / k` of `A [m, k]`, row-major.
    Rows(&'a (dyn Fn(usize, &mut [f32]) + Sync)),
}

impl<'a> Left<'a> {
    /// Packs this task's rows `r0..` with `pack(r0, m, a)`: from `a` itself, or from the
    /// rows `fill` writes into `buf` (then as rows `0..` of a `[rows, k]` matrix).
    fn pack_rows(
        &self,
        r0: usize,
        m: usize,
        k: usize,
        rows: usize,
        buf: &mut Vec<f32>,
        pack: impl FnOnce(usize, usize, Strided),
    ) {
        match self {
            Left::Strided(a) => pack(r0, m, *a),
            Left::Rows(fill) => {
                buf.resize(rows * k, 0.0);
                fill(r0, &mut buf[..rows * k]);
                pack(0, rows, Strided::row_major(&buf[..rows * k], k));
            }
        }
    }
}

/// Where the product goes: `[m, n]` storage (written in full), or each task's finished block
/// of rows handed to `consume(r0, rows)` from a buffer of the task's own (so an `[m, n]`
/// output too large to keep, the matching's scores, never exists: its consumer reads each
/// block while it is in cache).
pub enum Out<'a> {
    Slice(&'a mut [MaybeUninit<f32>]),
    Rows(&'a (dyn Fn(usize, &[f32]) + Sync)),
}

/// Runs `task(state, t, rows_out)` for each block `t` of `block` rows in parallel, `state`
/// per thread (from `init`); `rows_out` is the block's `[rows, n]` output, which `task` writes
/// in full.
fn for_each_block<S>(
    out: Out,
    (m, n, block): (usize, usize, usize),
    init: impl Fn() -> S + Sync + Send,
    task: impl Fn(&mut S, usize, &mut [MaybeUninit<f32>]) + Sync + Send,
) {
    match out {
        Out::Slice(c) => c[..m * n]
            .par_chunks_mut(block * n)
            .enumerate()
            .for_each_init(&init, |s, (t, rows)| task(s, t, rows)),
        Out::Rows(consume) => (0..m.div_ceil(block)).into_par_iter().for_each_init(
            || (init(), Vec::new()),
            |(s, buf): &mut (S, Vec<MaybeUninit<f32>>), t| {
                let len = (m - t * block).min(block) * n;
                buf.resize(len, MaybeUninit::uninit());
                task(s, t, &mut buf[..len]);
                // SAFETY: `task` wrote every value of the block.
                let rows = unsafe { &*(&buf[..len] as *const [MaybeUninit<f32>] as *const [f32]) };
                consume(t * block, rows);
            },
        ),
    }
}

/// What is applied to each output value as it is stored: `+ bias[col]`, `+ add[row, col]`
/// (a row-major `[m, n]` matrix: a residual sum), then ReLU.
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub add: Option<&'a [f32]>,
    pub relu: bool,
}

/// `c [m, n] (row-major) = a [m, k] b [k, n]`, then the epilogue, in `arith`.
///
/// # Panics
/// When the CPU lacks the arithmetic ([`Arith::available`]) or an operand is smaller than its
/// dimensions say: callers check availability and pass consistent shapes.
pub fn matmul(arith: Arith, dims: (usize, usize, usize), a: Strided, b: Strided, c: &mut [f32], ep: Epilogue) {
    assert!(a.covers(dims.0, dims.2), "operands smaller than their dimensions");
    matmul_into(arith, dims, Left::Strided(a), b, Out::Slice(uninit(c)), ep)
}

/// `a b` (then the epilogue) as a new row-major `[m, n]` vector: the kernels write every
/// value, so the output is never zeroed first (a pass over it, fresh pages for large ones).
pub fn matmul_new(arith: Arith, dims: (usize, usize, usize), a: Left, b: Strided, ep: Epilogue) -> Vec<f32> {
    if let Left::Strided(a) = a {
        assert!(a.covers(dims.0, dims.2), "operands smaller than their dimensions");
    }
    let len = dims.0 * dims.1;
    let mut c = Vec::with_capacity(len);
    matmul_into(arith, dims, a, b, Out::Slice(&mut c.spare_capacity_mut()[..len]), ep);
    // SAFETY: the kernels wrote all `m * n` values (every tile of every row block).
    unsafe { c.set_len(len) };
    c
}

/// `a b` (then the epilogue) by blocks of rows, each handed to `consume(r0, rows)` as a
/// row-major `[rows, n]` slice (see [`Out::Rows`]); blocks arrive in any order, in parallel.
pub fn matmul_consume(
    arith: Arith,
    dims: (usize, usize, usize),
    a: Strided,
    b: Strided,
    ep: Epilogue,
    consume: &(dyn Fn(usize, &[f32]) + Sync),
) {
    assert!(a.covers(dims.0, dims.2), "operands smaller than their dimensions");
    matmul_into(arith, dims, Left::Strided(a), b, Out::Rows(consume), ep)
}

/// `c` seen as storage the kernels only write before they read (sound: any f32 is a valid
/// `MaybeUninit<f32>`).
fn uninit(c: &mut [f32]) -> &mut [MaybeUninit<f32>] {
    // SAFETY: same layout; nothing uninitialised is written into `c`.
    unsafe { &mut *(c as *mut [f32] as *mut [MaybeUninit<f32>]) }
}

/// [`matmul`] into storage that may be uninitialised: on return its first `m * n` values are
/// written. `Left::Strided` operands are checked by the callers above.
fn matmul_into(arith: Arith, dims: (usize, usize, usize), a: Left, b: Strided, c: Out, ep: Epilogue) {
    let isa = Isa::best(arith).unwrap_or_else(|| panic!("{arith:?} kernels are not available on this CPU"));
    matmul_on(arith, isa, dims, a, b, c, ep)
}

/// [`matmul`] in `arith` on `isa`, which the CPU must have for it.
fn matmul_on(arith: Arith, isa: Isa, (m, n, k): (usize, usize, usize), a: Left, b: Strided, c: Out, ep: Epilogue) {
    assert!(
        isa.runs(arith),
        "{arith:?} kernels on {isa:?} are not available on this CPU"
    );
    assert!(
        b.covers(k, n) && !matches!(&c, Out::Slice(c) if c.len() < m * n),
        "operands smaller than their dimensions"
    );
    assert!(
        ep.bias.is_none_or(|bias| bias.len() >= n),
        "bias shorter than the output width"
    );
    assert!(
        ep.add.is_none_or(|add| add.len() >= m * n),
        "sum smaller than the output"
    );
    if m == 0 || n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    match (arith, isa) {
        (Arith::F32, Isa::Avx2) => driver::<f32, avx2::Avx2>(m, n, k, a, b, c, ep),
        (Arith::F32, Isa::Avx512) => driver::<f32, avx512::Avx512>(m, n, k, a, b, c, ep),
        (Arith::Bf16, Isa::Avx512) => driver::<Bf16, avx512::Avx512>(m, n, k, a, b, c, ep),
        (Arith::Bf16, Isa::Amx) => amx::matmul(m, n, k, a, b, c, ep),
        (Arith::Bf16, Isa::Avx2) | (Arith::F32, Isa::Amx) => unreachable!("refused by Isa::runs above"),
    }
}

/// bf16 of `x`, rounded to nearest even (NaN stays NaN).
#[inline]
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    (bits.wrapping_add(round) >> 16) as u16
}

thread_local! {
    /// Packed `B` panels, kept by each thread for its next product: a fresh vector for each
    /// product (zeroed, then written) made packing a fifth of a 512-row linear layer's time.
    static F32_PANELS: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
    static BF16_PANELS: Cell<Vec<Bf16>> = const { Cell::new(Vec::new()) };
}

/// The packed element of one arithmetic: how values pack and where a thread keeps its panels.
/// The instructions that multiply them are an ISA's [`Tiles`].
trait Kernel: Copy + Default + Send + Sync + 'static {
    /// Depth of `k` one packed element covers (1 for f32, a pair for bf16).
    const DEPTH: usize;
    /// Packs `values[0..DEPTH]` (zero past the end) into one element.
    fn pack(values: [f32; 2]) -> Self;
    /// Whether a row-major `A` is read in place (`DIRECT` tiles), not packed.
    const DIRECT: bool;
    /// This thread's storage for packed `B` panels, taken by a product (empty while another
    /// product on this thread holds it) and given back ([`Kernel::put_scratch`]) after it.
    fn take_scratch() -> Vec<Self>;
    fn put_scratch(v: Vec<Self>);
}

/// One ISA's 12 x 32 register tile over packed panels of `K`: what an ISA of this folder
/// implements (its file, beside its `Isa` variant and its line in [`matmul_on`]).
trait Tiles<K: Kernel> {
    /// Depth of a slice of `k` in f32 elements (a bf16 slice holds half as many pairs).
    const KC: usize;

    /// `rows x cols` values of `out` (rows `<= MR`, cols `<= NR`) from `inp.depth` packed
    /// depths: `out` overwritten on the first slice of `k`, added to after it, the epilogue
    /// (bias from column `col0`, sum, ReLU) applied on the last. `A` is read in place
    /// (`a[r * lda + kk]`) when `inp.lda > 0`, packed (`a[kk * MR + r]`) otherwise.
    ///
    /// # Safety
    /// The CPU has the ISA; `inp` and `out` point at that many values (see `driver`).
    unsafe fn run(inp: TileIn<K>, out: TileOut, ep: Epilogue, col0: usize);
}

impl Kernel for f32 {
    const DEPTH: usize = 1;
    const DIRECT: bool = true;
    fn take_scratch() -> Vec<f32> {
        F32_PANELS.take()
    }
    fn put_scratch(v: Vec<f32>) {
        F32_PANELS.set(v)
    }
    fn pack(values: [f32; 2]) -> Self {
        values[0]
    }
}

/// A pair of bf16 values along `k` (the even one in the low half), as `vdpbf16ps` reads them.
#[derive(Debug, Clone, Copy, Default)]
#[repr(transparent)]
struct Bf16(u32);

impl Kernel for Bf16 {
    const DEPTH: usize = 2;
    const DIRECT: bool = false;
    fn take_scratch() -> Vec<Bf16> {
        BF16_PANELS.take()
    }
    fn put_scratch(v: Vec<Bf16>) {
        BF16_PANELS.set(v)
    }
    fn pack(values: [f32; 2]) -> Self {
        Bf16(to_bf16(values[0]) as u32 | (to_bf16(values[1]) as u32) << 16)
    }
}

/// Packs `b [k, n]` into `ceil(n / 32)` panels of `[max(1, ceil(k / DEPTH)), 32]` elements
/// (zero past `k` and `n`; every element is written) at the start of `packed`, which grows
/// when short.
fn pack_b<K: Kernel>(k: usize, n: usize, b: Strided, packed: &mut Vec<K>) {
    let kd = k.div_ceil(K::DEPTH).max(1);
    let len = n.div_ceil(NR) * kd * NR;
    if packed.len() < len {
        packed.resize(len, K::default());
    }
    let packed = &mut packed[..len];
    if b.rows == 1 && K::DEPTH == 1 && k > 0 {
        // `b` transposed in memory (each column contiguous, as `y^T` of a row-major `y`): read
        // each column once and scatter it down its panel.
        packed.par_chunks_mut(kd * NR).enumerate().for_each(|(p, panel)| {
            let w = NR.min(n - p * NR);
            for l in 0..NR {
                if l < w {
                    let col = &b.data[(p * NR + l) * b.cols..(p * NR + l) * b.cols + k];
                    for (d, &x) in col.iter().enumerate() {
                        panel[d * NR + l] = K::pack([x, 0.0]);
                    }
                } else {
                    (0..kd).for_each(|d| panel[d * NR + l] = K::default());
                }
            }
        });
        return;
    }
    if b.cols == 1 && K::DEPTH == 1 && k > 0 {
        // `b` row-major (a weight matrix): each panel row is a run of up to 32 contiguous values.
        packed.par_chunks_mut(kd * NR).enumerate().for_each(|(p, panel)| {
            let w = NR.min(n - p * NR);
            for (d, row) in panel.chunks_mut(NR).enumerate() {
                let (run, pad) = row.split_at_mut(w);
                for (e, &x) in run.iter_mut().zip(&b.data[d * b.rows + p * NR..][..w]) {
                    *e = K::pack([x, 0.0]);
                }
                pad.fill(K::default()); // lanes no tile stores, kept finite
            }
        });
        return;
    }
    packed.par_chunks_mut(kd * NR).enumerate().for_each(|(p, panel)| {
        for (kk, row) in panel.chunks_mut(NR).enumerate() {
            for (l, e) in row.iter_mut().enumerate() {
                let col = p * NR + l;
                let at = |d: usize| if d < k && col < n { b.at(d, col) } else { 0.0 };
                *e = K::pack([at(kk * K::DEPTH), at(kk * K::DEPTH + 1)]);
            }
        }
    });
}

/// Packs rows `r0..r0 + MB * MR` of `a [m, k]` into `MB` panels of `[max(1, ceil(k / DEPTH)), MR]`.
fn pack_a<K: Kernel>(r0: usize, m: usize, k: usize, a: Strided, out: &mut [K]) {
    let kd = k.div_ceil(K::DEPTH).max(1);
    if a.cols == 1 && K::DEPTH == 1 {
        // `a` row-major (activations): read each row once and scatter it down its panel
        // (`out` is reused across tasks, so the padding rows are written too).
        for (t, panel) in out.chunks_mut(kd * MR).enumerate() {
            for r in 0..MR {
                let i = r0 + t * MR + r;
                if i < m && k > 0 {
                    for (d, &x) in a.data[i * a.rows..][..k].iter().enumerate() {
                        panel[d * MR + r] = K::pack([x, 0.0]);
                    }
                } else {
                    (0..kd).for_each(|d| panel[d * MR + r] = K::default());
                }
            }
        }
        return;
    }
    for (t, panel) in out.chunks_mut(kd * MR).enumerate() {
        for (kk, row) in panel.chunks_mut(MR).enumerate() {
            for (r, e) in row.iter_mut().enumerate() {
                let i = r0 + t * MR + r;
                let at = |d: usize| if d < k && i < m { a.at(i, d) } else { 0.0 };
                *e = K::pack([at(kk * K::DEPTH), at(kk * K::DEPTH + 1)]);
            }
        }
    }
}

/// The blocked product on the register tiles `T` (whose ISA the CPU must have).
#[cfg(target_arch = "x86_64")]
fn driver<K: Kernel, T: Tiles<K>>(m: usize, n: usize, k: usize, a: Left, b: Strided, c: Out, ep: Epilogue) {
    // An empty `k` packs one depth of zeros (the output is the epilogue of zero).
    let kd = k.div_ceil(K::DEPTH).max(1);
    let kc = (T::KC / K::DEPTH).max(1);
    let mut bp = K::take_scratch();
    pack_b::<K>(k, n, b, &mut bp);
    let panels = n.div_ceil(NR);
    for_each_block(
        c,
        (m, n, MB * MR),
        <(Vec<K>, Vec<f32>)>::default,
        |(ap, buf): &mut (Vec<K>, Vec<f32>), task, c_rows| {
            let r0 = task * MB * MR;
            let rows = (m - r0).min(MB * MR);
            // A row-major `A` (or one made on demand) is read in place by f32 tiles: packing
            // cost about a third of the multiply-adds of a 256 x 256 layer's task.
            let mut direct: Option<(*const f32, usize)> = None;
            if K::DIRECT && k > 0 {
                match a {
                    Left::Strided(s) if s.cols == 1 && s.rows > 0 => {
                        direct = Some((s.data[r0 * s.rows..].as_ptr(), s.rows))
                    }
                    Left::Rows(fill) => {
                        buf.resize(rows * k, 0.0);
                        fill(r0, &mut buf[..rows * k]);
                        direct = Some((buf.as_ptr(), k));
                    }
                    Left::Strided(_) => {}
                }
            }
            if direct.is_none() {
                ap.resize(MB * kd * MR, K::default());
                a.pack_rows(r0, m, k, rows, buf, |r0, m, a| pack_a::<K>(r0, m, k, a, ap));
            }
            let tiles = (m - r0).div_ceil(MR).min(MB);
            for k0 in (0..kd).step_by(kc) {
                let (depth, first, last) = (kc.min(kd - k0), k0 == 0, k0 + kc >= kd);
                for p in 0..panels {
                    let cols = (n - p * NR).min(NR);
                    for t in 0..tiles {
                        let rows = (m - r0 - t * MR).min(MR);
                        // SAFETY: the panels hold `kd` depths of `MR` / `NR` elements; the
                        // tile's rows and columns lie in this task's rows of `c`.
                        unsafe {
                            // Direct: `K` is f32 (`K::DIRECT`), rows `t * MR..` from column k0.
                            let (a_slice, lda) = match direct {
                                Some((a0, lda)) => ((a0 as *const K).add(t * MR * lda + k0), lda),
                                None => (ap.as_ptr().add((t * kd + k0) * MR), 0),
                            };
                            let b_slice = bp.as_ptr().add((p * kd + k0) * NR);
                            let c_tile = (c_rows.as_mut_ptr() as *mut f32).add(t * MR * n + p * NR);
                            let at = task * MB * MR * n + t * MR * n + p * NR;
                            let tile = TileOut {
                                c: c_tile,
                                add: ep.add.map_or(std::ptr::null(), |s| s.as_ptr().add(at)),
                                ldc: n,
                                rows,
                                cols,
                                first,
                                last,
                            };
                            let inp = TileIn {
                                depth,
                                a: a_slice,
                                lda,
                                b: b_slice,
                            };
                            T::run(inp, tile, ep, p * NR);
                        }
                    }
                }
            }
        },
    );
    K::put_scratch(bp);
}

/// Where a register tile goes: `rows x cols` values at `c` (row stride `ldc`), the first
/// slice of `k` (overwrite) and the last (apply the epilogue).
struct TileOut {
    c: *mut f32,
    /// The epilogue's sum at the tile (same strides as `c`), or null.
    add: *const f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    first: bool,
    last: bool,
}

/// What a register tile reads: `depth` packed depths of `a` (packed, or `DIRECT` rows at
/// stride `lda`) and of `b`'s panel.
#[derive(Clone, Copy)]
struct TileIn<K> {
    depth: usize,
    a: *const K,
    lda: usize,
    b: *const K,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `a b (+ bias, relu)` in f64, from values already rounded as the kernel sees them.
    fn reference(
        (m, n, k): (usize, usize, usize),
        a: Strided,
        b: Strided,
        ep: Epilogue,
        round: impl Fn(f32) -> f32,
    ) -> Vec<f64> {
        let mut c = vec![0.0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s: f64 = (0..k)
                    .map(|d| round(a.at(i, d)) as f64 * round(b.at(d, j)) as f64)
                    .sum();
                s += ep.bias.map_or(0.0, |bias| bias[j] as f64);
                s += ep.add.map_or(0.0, |add| add[i * n + j] as f64);
                c[i * n + j] = if ep.relu { s.max(0.0) } else { s };
            }
        }
        c
    }

    fn values(len: usize, seed: usize) -> Vec<f32> {
        (0..len)
            .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.0 - 1.0) * 1.3)
            .collect()
    }

    /// Sizes with every kind of tail: rows past a tile and a task, columns past a vector and
    /// a panel, depths past a slice of `k` and odd (a bf16 pair half empty); transposed
    /// operands; bias, a sum and ReLU. One thread runs them in this order, so the products
    /// after `50 x 70 x 600` pack into the storage it left (no stale depth may leak in).
    #[test]
    fn products_match_f64_on_tails_strides_and_epilogues() {
        let bf16 = |x: f32| f32::from_bits((to_bf16(x) as u32) << 16);
        for (arith, isa) in [
            (Arith::F32, Isa::Avx512),
            (Arith::F32, Isa::Avx2),
            (Arith::Bf16, Isa::Avx512),
            (Arith::Bf16, Isa::Amx),
        ] {
            if !isa.runs(arith) {
                eprintln!("{arith:?} kernels on {isa:?} unavailable on this CPU: skipped");
                continue;
            }
            for (m, n, k) in [
                (1, 1, 1),
                (13, 17, 5),
                (61, 33, 257),
                (50, 70, 600),
                (12, 32, 256),
                (64, 48, 64),
                (3, 5, 0),
            ] {
                // `pad`: rows longer than the operand's width (a view into a wider matrix).
                for (transposed, relu, pad) in [(false, false, 0), (true, true, 0), (false, true, 0), (false, false, 3)]
                {
                    let (av, bv) = (values(m * (k + pad), 1), values(k * (n + pad), 2));
                    let bias = values(n, 3);
                    let (a, b) = if transposed {
                        (Strided::row_major(&av, m).t(), Strided::row_major(&bv, k).t())
                    } else {
                        (Strided::row_major(&av, k + pad), Strided::row_major(&bv, n + pad))
                    };
                    let sum = values(m * n, 4);
                    let ep = Epilogue {
                        bias: relu.then_some(&bias[..]),
                        add: (pad > 0 || transposed).then_some(&sum[..]),
                        relu,
                    };
                    let mut c = vec![f32::NAN; m * n];
                    matmul_on(
                        arith,
                        isa,
                        (m, n, k),
                        Left::Strided(a),
                        b,
                        Out::Slice(uninit(&mut c)),
                        ep,
                    );
                    // The same rows made on demand, block by block.
                    let fill = |r0: usize, block: &mut [f32]| {
                        for (i, row) in block.chunks_exact_mut(k.max(1)).enumerate() {
                            row.iter_mut().enumerate().for_each(|(d, x)| *x = a.at(r0 + i, d));
                        }
                    };
                    let mut c_rows = vec![f32::NAN; m * n];
                    matmul_on(
                        arith,
                        isa,
                        (m, n, k),
                        Left::Rows(&fill),
                        b,
                        Out::Slice(uninit(&mut c_rows)),
                        ep,
                    );
                    assert_eq!(c, c_rows, "{arith:?} {isa:?} {m}x{n}x{k}: rows on demand differ");
                    let want = match arith {
                        Arith::F32 => reference((m, n, k), a, b, ep, |x| x),
                        Arith::Bf16 => reference((m, n, k), a, b, ep, bf16),
                    };
                    let scale = (k as f64).sqrt().max(1.0);
                    let err = c
                        .iter()
                        .zip(&want)
                        .map(|(x, y)| (*x as f64 - y).abs())
                        .fold(0.0, f64::max);
                    assert!(
                        err < 1e-5 * scale,
                        "{arith:?} {isa:?} {m}x{n}x{k} transposed {transposed} pad {pad}: off by {err}"
                    );
                }
            }
        }
    }

    #[test]
    fn bf16_rounds_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(to_bf16(-2.5), 0xc020);
        assert!(f32::from_bits((to_bf16(f32::NAN) as u32) << 16).is_nan());
        assert_eq!(to_bf16(f32::INFINITY), 0x7f80);
    }
}
