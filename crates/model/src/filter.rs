//! Outlier filtering of weighted correspondences before the pose solve. The top-k filter runs
//! on the device on every backend (burn's top-k on burn-ndarray, a rank-and-scatter one on
//! the Cube backends); RANSAC reads the kept correspondences to the host.

use burn::tensor::{IndexingUpdateOp, Int, Tensor};
use superreg_geometry::ransac::RansacConfig;

use crate::matching::Correspondences;
use superreg_kernels::backend::uses_host_kernels;

/// An outlier filter by name: `[matcher] filter` (at inference) and `train_filter`; its
/// parameters are the other fields of [`FilterConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Filter {
    /// Keep the `top_k_fraction` with the highest weights (`floor(fraction K)`, at least
    /// `min_keep`): the paper's correlation filter (15 %).
    #[default]
    TopK,
    /// Use every correspondence with its weight.
    None,
    /// RANSAC on the correspondences (the `ransac_top_k` fraction of them when set); no
    /// gradient.
    Ransac,
}

/// The filters and their parameters: the keys of a config's `[matcher]` after the
/// matcher's own. Keys left out take the paper's values (top 15 %) and RANSAC's defaults.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct FilterConfig {
    /// At inference (`eval`, `register`, validation): the paper's Table 4 treats the filter
    /// as an inference choice.
    pub filter: Filter,
    /// In training, i.e. on an autodiff device: `top_k` (the default; superreg's demo trains
    /// better with it, BENCHMARKS.md) or `none` (the released code).
    pub train_filter: Filter,
    pub top_k_fraction: f64,
    pub min_keep: usize,
    pub ransac_iterations: usize,
    /// A correspondence is an inlier when it lands closer than this (model units).
    pub ransac_threshold: f64,
    /// RANSAC on the top fraction only (absent: on all correspondences).
    pub ransac_top_k: Option<f64>,
}

impl Default for FilterConfig {
    fn default() -> Self {
        let r = RansacConfig::default();
        Self {
            filter: Filter::TopK,
            train_filter: Filter::TopK,
            top_k_fraction: 0.15,
            min_keep: 3,
            ransac_iterations: r.iterations,
            ransac_threshold: r.inlier_threshold,
            ransac_top_k: None,
        }
    }
}

impl FilterConfig {
    /// The checks of the filter keys; the error names the key (`matcher.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        if self.train_filter == Filter::Ransac {
            return Err(
                "matcher.train_filter: \"ransac\" has no gradient; use \"top_k\" or \"none\" in training".into(),
            );
        }
        if !(self.top_k_fraction > 0.0 && self.top_k_fraction <= 1.0) {
            return Err(format!(
                "matcher.top_k_fraction: must be in (0, 1], got {}",
                self.top_k_fraction
            ));
        }
        if let Some(f) = self.ransac_top_k.filter(|f| !(*f > 0.0 && *f <= 1.0)) {
            return Err(format!("matcher.ransac_top_k: must be in (0, 1], got {f}"));
        }
        if !(self.ransac_threshold.is_finite() && self.ransac_threshold > 0.0) {
            return Err(format!(
                "matcher.ransac_threshold: must be a positive number, got {}",
                self.ransac_threshold
            ));
        }
        Ok(())
    }

    /// How many of `k` correspondences `filter` passes on, the highest-weighted first;
    /// `None`: all of them, as they are.
    pub fn kept(&self, filter: Filter, k: usize) -> Option<usize> {
        match filter {
            Filter::TopK => Some(top_k_count(k, self.top_k_fraction, self.min_keep)),
            Filter::Ransac => self.ransac_top_k.map(|f| top_k_count(k, f, 3)),
            Filter::None => None,
        }
    }

    /// RANSAC's settings, drawing from `seed`.
    pub fn ransac(&self, seed: u64) -> RansacConfig {
        RansacConfig {
            iterations: self.ransac_iterations,
            inlier_threshold: self.ransac_threshold,
            seed,
        }
    }
}

/// How many of `k` correspondences the top-k filter keeps.
pub fn top_k_count(k: usize, fraction: f64, min_keep: usize) -> usize {
    (((k as f64) * fraction).floor() as usize).max(min_keep).min(k)
}

/// The `count` highest-weighted correspondences, in decreasing weight order.
pub fn keep_top(c: &Correspondences, count: usize) -> Correspondences {
    let positions = if uses_host_kernels(&c.weights.device()) {
        c.weights.clone().topk_with_indices(count, 0).1
    } else {
        device_top_k(c.weights.clone(), count)
    };
    c.select(positions)
}

/// Positions of the `count` largest values of `w [K]`, largest first, without a sort: burn's
/// top-k sorts on the host on the Cube backends. Each value's rank is the number of values
/// that beat it (larger, or equal at a lower position, so the ranks are a permutation), and
/// scattering positions by rank orders them. `K^2` comparisons: `K` is a pair's superpoint
/// count (~1,500 at most on 3DMatch), small work for a device.
pub fn device_top_k(w: Tensor<1>, count: usize) -> Tensor<1, Int> {
    let k = w.dims()[0];
    let device = w.device();
    let w = w.detach();
    let wj = w.clone().reshape([1, k]).expand([k, k]);
    let wi = w.reshape([k, 1]).expand([k, k]);
    let pos = Tensor::<1, Int>::arange(0..k as i64, &device);
    let earlier = pos
        .clone()
        .reshape([1, k])
        .expand([k, k])
        .lower(pos.clone().reshape([k, 1]).expand([k, k]));
    let beats = wj.clone().greater(wi.clone()).bool_or(wj.equal(wi).bool_and(earlier));
    let rank = beats.int().sum_dim(1).reshape([k]);
    Tensor::<1, Int>::zeros([k], &device)
        .scatter(0, rank, pos, IndexingUpdateOp::Add)
        .narrow(0, 0, count)
}

/// Host copy of a weight vector (one counted read).
pub fn host_weights(w: &Tensor<1>) -> Vec<f64> {
    superreg_kernels::host::floats_f64(w.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    /// The device top-k orders like a stable descending sort on the host, ties included,
    /// for every count from 1 to all.
    #[test]
    fn device_top_k_matches_a_host_sort() {
        let device = crate::inference_device();
        // 37 values with repeats (ties) and a negative one.
        let w: Vec<f32> = (0..37).map(|i| ((i * 7919) % 11) as f32 * 0.1 - 0.05).collect();
        let mut order: Vec<usize> = (0..w.len()).collect();
        order.sort_by(|&a, &b| w[b].total_cmp(&w[a]).then(a.cmp(&b)));
        let t = Tensor::<1>::from_data(TensorData::new(w.clone(), [w.len()]), &device);
        for count in [1, 5, 36, 37] {
            let got = superreg_kernels::host::indices(device_top_k(t.clone(), count));
            let want: Vec<u32> = order[..count].iter().map(|&i| i as u32).collect();
            assert_eq!(got, want, "count {count}");
        }
    }
}
