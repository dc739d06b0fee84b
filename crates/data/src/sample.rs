//! What a dataset hands to training and evaluation: one registration pair.

use superreg_geometry::transform::Rigid;

/// A source, a target and the ground-truth pose mapping source into target.
#[derive(Debug, Clone, PartialEq)]
pub struct PairSample {
    pub src: Vec<[f32; 3]>,
    pub tgt: Vec<[f32; 3]>,
    pub pose: Rigid,
    /// Per-point overlap labels where the dataset defines them (ModelNet: the point survives
    /// the other cloud's crop); otherwise the loader computes them geometrically.
    pub src_overlap: Option<Vec<bool>>,
    pub tgt_overlap: Option<Vec<bool>>,
    /// The clean, uncropped shape in the target frame (ModelNet's Chamfer distance needs it).
    pub raw: Option<Vec<[f32; 3]>>,
}

/// The three splits every dataset has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    Train,
    Val,
    Test,
}

/// A split of a registration dataset. `seed` fixes every random choice of `get` (the loader
/// derives it from the config seed, the epoch for training, and the index), so a sample is a
/// pure function of `(index, seed)`.
pub trait PairDataset: Send + Sync {
    fn len(&self) -> usize;

    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn get(&self, index: usize, seed: u64) -> Result<PairSample, String>;
}

/// Item `index` of a split's `items`, or the error every dataset gives for an index past its
/// end (`what` names the dataset).
pub fn item<'a, T>(items: &'a [T], index: usize, what: &str) -> Result<&'a T, String> {
    items
        .get(index)
        .ok_or_else(|| format!("{what} pair {index} out of range (the split has {})", items.len()))
}

/// A well-mixed 64-bit seed from several parts (splitmix64 steps), so that nearby indices or
/// epochs give unrelated random streams.
pub fn mix_seed(parts: &[u64]) -> u64 {
    let mut h = 0x9E37_79B9_7F4A_7C15u64;
    for &p in parts {
        h ^= p
            .wrapping_add(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(h << 6)
            .wrapping_add(h >> 2);
        let mut z = h;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        h = z ^ (z >> 31);
    }
    h
}
