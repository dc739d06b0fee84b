//! The data a convolution's host kernels share, on a floor below them: the geometry of one
//! convolution ([`ConvSites`]), its inputs as the per-query kernels read them ([`Conv`]) and the
//! kernel that runs ([`Level`]). The portable path (`inference`) and the AVX-512 one (`avx512`)
//! both read these; neither imports the other's types.

/// One convolution's geometry as points: queries, supports, the `[queries, limit]` neighbour
/// indices (`supports` marks an empty slot) and the kernel.
#[derive(Debug, Clone)]
pub struct ConvSites {
    pub query: Vec<[f32; 3]>,
    pub support: Vec<[f32; 3]>,
    pub neighbors: Vec<u32>,
    pub limit: usize,
    pub kernel: Vec<[f32; 3]>,
    pub extent: f32,
    /// Each query's local frame, in which its neighbours' offsets are read; `None`: the
    /// cloud's own axes.
    pub frames: Option<Vec<superreg_geometry::frames::Frame>>,
}

/// One convolution's inputs as the per-query kernels read them.
pub(crate) struct Conv<'a> {
    pub sites: &'a ConvSites,
    /// `[supports, c]`.
    pub f: &'a [f32],
    pub c: usize,
    /// Whether each support's features sum above zero (the neighbours that count).
    pub positive: Vec<bool>,
    /// The kernel each query runs.
    pub level: Level,
}

/// Which kernel runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Level {
    Portable,
    /// The portable query compiled for AVX2 + FMA (256-bit vectors for its channel loops).
    Avx2,
    Avx512,
}
