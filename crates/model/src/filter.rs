//! Outlier filtering of weighted correspondences before the pose solve.

use burn::tensor::Tensor;
use superreg_geometry::ransac::RansacConfig;

use crate::matching::Correspondences;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Filter {
    /// Keep the `fraction` with the highest weights (`floor(fraction K)`, at least `min_keep`):
    /// the paper's correlation filter (15 %).
    TopK { fraction: f64, min_keep: usize },
    /// Use every correspondence with its weight.
    None,
    /// RANSAC on the (optionally top-k filtered) correspondences; no gradient.
    Ransac { ransac: RansacConfig, top_k: Option<f64> },
}

impl Default for Filter {
    fn default() -> Self {
        Filter::TopK {
            fraction: 0.15,
            min_keep: 3,
        }
    }
}

/// How many of `k` correspondences the top-k filter keeps.
pub fn top_k_count(k: usize, fraction: f64, min_keep: usize) -> usize {
    (((k as f64) * fraction).floor() as usize).max(min_keep).min(k)
}

/// The `count` highest-weighted correspondences, in decreasing weight order, and the
/// positions they had in `c`.
pub fn keep_top(c: &Correspondences, count: usize) -> (Correspondences, Vec<usize>) {
    let (w, idx) = c.weights.clone().topk_with_indices(count, 0);
    let kept: Vec<usize> = idx
        .into_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .expect("indices")
        .into_iter()
        .map(|v| v as usize)
        .collect();
    (
        Correspondences {
            src: kept.iter().map(|&i| c.src[i]).collect(),
            tgt: kept.iter().map(|&i| c.tgt[i]).collect(),
            weights: w,
        },
        kept,
    )
}

/// Host copy of a weight vector.
pub fn host_weights(w: &Tensor<1>) -> Vec<f64> {
    w.clone()
        .into_data()
        .convert::<f64>()
        .try_into_vec::<f64>()
        .expect("weights")
}
