//! What a forward pass returns: each side's padded superpoints with their enhanced features
//! and overlap logits, and the head's correspondences and poses. Its own module so that the
//! model (which makes it) and the losses (which read it) do not import each other.

use burn::tensor::Tensor;

use crate::head::HeadOutput;

/// One side's superpoints, padded.
#[derive(Debug, Clone)]
pub struct Superpoints {
    /// `[B, max_len, 3]`.
    pub points: Tensor<3>,
    /// Enhanced features `[B, max_len, D]`.
    pub feats: Tensor<3>,
    /// Overlap logits `[B, max_len]`.
    pub overlap_logits: Tensor<2>,
    pub lengths: Vec<usize>,
    /// Each pair's positions on the host, from the batch (never read back from the device).
    pub host: Vec<Vec<[f32; 3]>>,
}

impl Superpoints {
    /// Positions of pair `b`'s superpoints on the host (the ground-truth computations of the
    /// losses and of the labels need them there).
    pub fn host_points(&self, b: usize) -> Vec<[f32; 3]> {
        self.host[b].clone()
    }
}

#[derive(Debug, Clone)]
pub struct ModelOutput {
    pub src: Superpoints,
    pub tgt: Superpoints,
    pub head: HeadOutput,
}
