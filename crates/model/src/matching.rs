//! Superpoint matching: the normalised correlation `C` of a batch of pairs, then one
//! correspondence per superpoint of the smaller cloud with weight `C(x_i, y_i)`.
//!
//! Padding is described by the true lengths of each pair; padded rows and columns of `C` are
//! exactly zero.

use burn::module::{Module, Param};
use burn::tensor::activation::softplus;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use superreg_kernels::argmax::{block_max, softmax_block_max, softmax_product_max};
use superreg_kernels::host::index_tensor;
use superreg_kernels::precision::{Precision, matmul_abt};
use superreg_kernels::reduce;
use superreg_kernels::softmax::softmax;

/// Stand-in for minus infinity in masked logits (keeps softmax free of NaN).
const MASKED: f64 = -1e9;

/// How `C` is normalised; `[matcher] kind` in a config, by these names in snake case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatcherKind {
    /// `softmax(F_x F_y^T s)` over target superpoints: the paper's Eq. 1.
    GlobalSoftmax,
    /// `softmax(., rows) * softmax(., cols)`: the released code.
    DualSoftmax,
    /// Log-domain Sinkhorn with a slack row and column (the ablation of Table 5).
    Sinkhorn,
}

/// What weighs a correspondence at inference (`[matcher] weight`), in the top-k ranking and
/// the Kabsch; training keeps the paper's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MatchWeight {
    /// `C(x_i, y_i)`: the paper's.
    #[default]
    Correlation,
    /// `C(x_i, y_i) o(x_i) o(y_i)`, with `o` the overlap head's probability that a superpoint
    /// lies in the other cloud: a match between superpoints the head places outside the
    /// overlap weighs less.
    CorrelationAndOverlap,
}

/// The matcher's keys of a config's `[matcher]` section; keys left out take the paper's
/// global softmax.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct MatcherConfig {
    pub kind: MatcherKind,
    /// The normalisation in training; left out, `kind`. A network trained with the global
    /// softmax infers best with the dual softmax, which also weighs each match by how much
    /// its target prefers it back (BENCHMARKS.md, "The network alone on the demo").
    pub train_kind: Option<MatcherKind>,
    /// Multiplies `F_x F_y^T`; `None` means `1 / sqrt(d)`.
    pub scale: Option<f64>,
    pub sinkhorn_iterations: usize,
    /// Reproduce the released code's affinity `-(S - softplus(alpha))`, which ranks *lower*
    /// similarity higher; superreg's default uses `+(S - softplus(alpha))`.
    pub sinkhorn_released_sign: bool,
    pub weight: MatchWeight,
}

impl Default for MatcherConfig {
    fn default() -> Self {
        Self {
            kind: MatcherKind::GlobalSoftmax,
            train_kind: None,
            scale: None,
            sinkhorn_iterations: 3,
            sinkhorn_released_sign: false,
            weight: MatchWeight::Correlation,
        }
    }
}

impl MatcherConfig {
    /// The factor on `f_x . f_y` for features of width `d`: the configured scale, or 1 / sqrt(d).
    pub fn scale_for(&self, d: usize) -> f64 {
        self.scale.unwrap_or(1.0 / (d as f64).sqrt())
    }

    /// The matcher a forward pass runs: `train_kind` when `training`, else `kind`.
    pub fn in_use(&self, training: bool) -> MatcherConfig {
        MatcherConfig {
            kind: match (training, self.train_kind) {
                (true, Some(k)) => k,
                _ => self.kind,
            },
            ..*self
        }
    }

    /// The checks of the matcher's keys; the error names the key (`matcher.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        let sinkhorn = |k: MatcherKind| k == MatcherKind::Sinkhorn;
        if self.train_kind.is_some_and(|t| sinkhorn(t) != sinkhorn(self.kind)) {
            return Err(
                "matcher.train_kind: Sinkhorn has learned parameters, so a network trained with it infers with it and the other way round".into(),
            );
        }
        if self.scale.is_some_and(|s| !(s.is_finite() && s > 0.0)) {
            return Err("matcher.scale: must be a positive number".into());
        }
        Ok(())
    }
}

/// The learnable parameters of the Sinkhorn matcher (alpha = beta = 1 at start).
#[derive(Module, Debug)]
pub struct SinkhornParams {
    pub alpha: Param<Tensor<1>>,
    pub beta: Param<Tensor<1>>,
}

impl SinkhornParams {
    pub fn new(device: &Device) -> Self {
        Self {
            alpha: Param::from_tensor(Tensor::from_floats([1.0], device)),
            beta: Param::from_tensor(Tensor::from_floats([1.0], device)),
        }
    }
}

/// `[B, len]` validity of padded rows.
pub fn valid_mask(lengths: &[usize], len: usize, device: &Device) -> Tensor<2, Bool> {
    let flags: Vec<bool> = lengths.iter().flat_map(|&l| (0..len).map(move |i| i < l)).collect();
    Tensor::from_bool(TensorData::new(flags, [lengths.len(), len]), device)
}

/// The scaled similarities `F_x F_y^T s` `[B, M, N]` before normalisation, the product in
/// `precision`.
pub fn scores(fx: Tensor<3>, fy: Tensor<3>, cfg: &MatcherConfig, precision: Precision) -> Tensor<3> {
    let scale = cfg.scale_for(fx.dims()[2]);
    // Scaling the smaller operand first: M x D values, not M x N.
    matmul_abt(fx * scale, fy, precision)
}

/// The global softmax's correspondences straight from the [`scores`], without forming `C`:
/// on burn-ndarray at inference (no gradient), where each weight is a row statistic
/// (`ops::argmax::softmax_block_max`). The same correspondences as [`correspondences`] of the
/// [`correlation`].
pub fn global_softmax_correspondences(
    scores: &Tensor<3>,
    lengths_x: &[usize],
    lengths_y: &[usize],
) -> Vec<Correspondences> {
    let device = scores.device();
    (0..lengths_x.len())
        .map(|b| {
            let (m, n) = (lengths_x[b], lengths_y[b]);
            let (weights, best) = softmax_block_max(scores, b, m, n, m <= n);
            anchored(weights, &best, m, n, &device)
        })
        .collect()
}

/// [`global_softmax_correspondences`] of [`scores`] from the features: on the host kernels
/// (burn-ndarray, no gradient, `precision` on this CPU) the scores are reduced block by block
/// as the product makes them and never stored (`ops::argmax::softmax_max_of_product`; an
/// `[M, N]` array of 8 MB on a 3DMatch pair); elsewhere through [`scores`].
pub fn global_softmax_from_features(
    fx: Tensor<3>,
    fy: Tensor<3>,
    cfg: &MatcherConfig,
    precision: Precision,
    lengths_x: &[usize],
    lengths_y: &[usize],
) -> Vec<Correspondences> {
    let device = fx.device();
    let arith = superreg_kernels::precision::host_arith(precision)
        .filter(|_| !device.is_autodiff() && superreg_kernels::backend::uses_host_kernels(&device));
    let Some(arith) = arith else {
        return global_softmax_correspondences(&scores(fx, fy, cfg, precision), lengths_x, lengths_y);
    };
    let scale = cfg.scale_for(fx.dims()[2]);
    let fx = fx * scale;
    (0..lengths_x.len())
        .map(|b| {
            let (m, n) = (lengths_x[b], lengths_y[b]);
            let (weights, best) = softmax_product_max(&fx, &fy, (b, m, n), m <= n, arith);
            anchored(weights, &best, m, n, &device)
        })
        .collect()
}

/// The correspondences of one pair from the anchor cloud's partners (`best`, host indices into
/// the other cloud) and their weights; the anchor is the smaller cloud (`m <= n`: the source).
fn anchored(weights: Tensor<1>, best: &[u32], m: usize, n: usize, device: &Device) -> Correspondences {
    let best = index_tensor(best, device);
    let all = Tensor::arange(0..m.min(n) as i64, device);
    let (src, tgt) = if m <= n { (all, best) } else { (best, all) };
    Correspondences { src, tgt, weights }
}

/// The normalised correlation `[B, M, N]` of features `fx [B, M, D]` and `fy [B, N, D]`; the
/// product in `precision` (as the model's other matmuls), the normalisation in f32.
pub fn correlation(
    fx: Tensor<3>,
    fy: Tensor<3>,
    lengths_x: &[usize],
    lengths_y: &[usize],
    cfg: &MatcherConfig,
    sinkhorn: Option<&SinkhornParams>,
    precision: Precision,
) -> Tensor<3> {
    let [b, m, _] = fx.dims();
    let n = fy.dims()[1];
    let device = fx.device();
    let scores = scores(fx, fy, cfg, precision);
    // Masks cost full passes over [B, M, N]: build them only when some pair is padded.
    let rows = lengths_x.iter().any(|&l| l < m).then(|| {
        valid_mask(lengths_x, m, &device)
            .unsqueeze_dim::<3>(2)
            .expand([b, m, n])
    });
    let cols = lengths_y.iter().any(|&l| l < n).then(|| {
        valid_mask(lengths_y, n, &device)
            .unsqueeze_dim::<3>(1)
            .expand([b, m, n])
    });
    let masked = |t: Tensor<3>, mask: &Option<Tensor<3, Bool>>, value: f64| match mask {
        Some(valid) => t.mask_fill(valid.clone().bool_not(), value),
        None => t,
    };
    let valid = match (&rows, &cols) {
        (Some(r), Some(c)) => Some(r.clone().bool_and(c.clone())),
        (r, c) => r.clone().or(c.clone()),
    };
    let c = match cfg.kind {
        MatcherKind::GlobalSoftmax => softmax(masked(scores, &cols, MASKED), 2),
        MatcherKind::DualSoftmax => {
            let over_cols = softmax(masked(scores.clone(), &cols, MASKED), 2);
            let over_rows = softmax(masked(scores, &rows, MASKED), 1);
            over_cols * over_rows
        }
        MatcherKind::Sinkhorn => {
            let p = sinkhorn.expect("the Sinkhorn matcher needs its parameters");
            let affinity = sinkhorn_affinity(scores.clamp_min(0.0), p, cfg);
            sinkhorn_plan(masked(affinity, &valid, MASKED), cfg)
        }
    };
    masked(c, &valid, 0.0)
}

/// RPM-style affinity `(S - softplus(alpha)) / (exp(beta) + 0.02)` of the clamped similarity.
fn sinkhorn_affinity(similarity: Tensor<3>, p: &SinkhornParams, cfg: &MatcherConfig) -> Tensor<3> {
    let alpha = softplus(p.alpha.val(), 1.0).reshape([1, 1, 1]);
    let temperature = p.beta.val().exp().add_scalar(0.02).reshape([1, 1, 1]);
    let affinity = (similarity - alpha) / temperature;
    if cfg.sinkhorn_released_sign {
        affinity.neg()
    } else {
        affinity
    }
}

/// Sinkhorn on affinities (padded entries already at `MASKED`): a zero slack row and column,
/// then alternating log-domain row and column normalisation (slack excluded), then `exp`.
fn sinkhorn_plan(affinity: Tensor<3>, cfg: &MatcherConfig) -> Tensor<3> {
    let [b, m, n] = affinity.dims();
    // Slack row and column of zeros.
    let device = affinity.device();
    let mut z = Tensor::cat(vec![affinity, Tensor::zeros([b, m, 1], &device)], 2);
    z = Tensor::cat(vec![z, Tensor::zeros([b, 1, n + 1], &device)], 1);
    for _ in 0..cfg.sinkhorn_iterations {
        let body = z.clone().slice([0..b, 0..m, 0..n + 1]);
        let body = body.clone() - reduce::logsumexp(body, 2);
        z = Tensor::cat(vec![body, z.slice([0..b, m..m + 1, 0..n + 1])], 1);
        let body = z.clone().slice([0..b, 0..m + 1, 0..n]);
        let body = body.clone() - reduce::logsumexp(body, 1);
        z = Tensor::cat(vec![body, z.slice([0..b, 0..m + 1, n..n + 1])], 2);
    }
    z.slice([0..b, 0..m, 0..n]).exp()
}

/// One pair's correspondences: superpoint indices and differentiable weights, all on the
/// device (read them with [`Correspondences::host_indices`] where the host needs them).
#[derive(Debug, Clone)]
pub struct Correspondences {
    /// `[K]` source superpoint indices.
    pub src: Tensor<1, Int>,
    /// `[K]` target superpoint indices.
    pub tgt: Tensor<1, Int>,
    /// `[K]`, `C(x_i, y_i)`; carries gradient to the features.
    pub weights: Tensor<1>,
}

impl Correspondences {
    pub fn len(&self) -> usize {
        self.weights.dims()[0]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Source and target indices on the host (two counted reads).
    pub fn host_indices(&self) -> (Vec<u32>, Vec<u32>) {
        (
            superreg_kernels::host::indices(self.src.clone()),
            superreg_kernels::host::indices(self.tgt.clone()),
        )
    }

    /// The weights times each end's overlap probability, `ox [M]` of the source superpoints
    /// and `oy [N]` of the target's ([`MatchWeight::CorrelationAndOverlap`]).
    pub fn times_overlap(self, ox: Tensor<1>, oy: Tensor<1>) -> Correspondences {
        let weights = self.weights * ox.select(0, self.src.clone()) * oy.select(0, self.tgt.clone());
        Correspondences { weights, ..self }
    }

    /// The correspondences at `positions` (an index tensor into these), in that order.
    pub fn select(&self, positions: Tensor<1, Int>) -> Correspondences {
        let weights = if superreg_kernels::backend::uses_host_kernels(&self.weights.device()) {
            self.weights.clone().select(0, positions.clone())
        } else {
            select_by_one_hot(self.weights.clone(), positions.clone())
        };
        Correspondences {
            src: self.src.clone().select(0, positions.clone()),
            tgt: self.tgt.clone().select(0, positions),
            weights,
        }
    }
}

/// `w[positions]` as `sum_k onehot[p, k] w[k]`, exact (the other terms add zeros). Its
/// backward is a column sum, parallel over `w`'s `K` entries, where burn-cubecl's `select`
/// backward is one thread looping over every position; `[P, K]` is at most a pair's
/// correlation matrix, small work on a device.
fn select_by_one_hot(w: Tensor<1>, positions: Tensor<1, Int>) -> Tensor<1> {
    let (k, p) = (w.dims()[0], positions.dims()[0]);
    let columns = Tensor::<1, Int>::arange(0..k as i64, &w.device()).reshape([1, k]);
    let one_hot = positions.reshape([p, 1]).equal(columns).float();
    (one_hot * w.reshape([1, k])).sum_dim(1).reshape([p])
}

/// Anchored on the cloud with fewer superpoints: each of its superpoints gets its argmax
/// partner in `C` (computed on the device; nothing is read back).
pub fn correspondences(c: &Tensor<3>, lengths_x: &[usize], lengths_y: &[usize]) -> Vec<Correspondences> {
    let device = c.device();
    let host = superreg_kernels::backend::uses_host_kernels(&device);
    (0..lengths_x.len())
        .map(|b| {
            let (m, n) = (lengths_x[b], lengths_y[b]);
            if host {
                // The block scanned in place (`ops::argmax`); the positions are host values.
                let (weights, best) = block_max(c, b, m, n, m <= n);
                return anchored(weights, &best, m, n, &device);
            }
            let cb: Tensor<2> = c.clone().slice([b..b + 1, 0..m, 0..n]).squeeze_dim(0);
            if m <= n {
                let (w, j) = reduce::max_dim_with_indices(cb, 1);
                Correspondences {
                    src: Tensor::arange(0..m as i64, &device),
                    tgt: j.squeeze_dim(1),
                    weights: w.squeeze_dim(1),
                }
            } else {
                let (w, i) = reduce::max_dim_with_indices(cb, 0);
                Correspondences {
                    src: i.squeeze_dim(0),
                    tgt: Tensor::arange(0..n as i64, &device),
                    weights: w.squeeze_dim(0),
                }
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use superreg_kernels::host::floats;

    /// The one-hot selection against burn's `select`: the same values, in order, and the same
    /// gradient (positions that repeat and entries nobody selects included).
    #[test]
    fn one_hot_selection_equals_select_with_its_gradient() {
        let device = crate::training_device();
        let values = vec![0.3f32, -1.2, 2.5, 0.0, 7.0, -0.4];
        let positions = || index_tensor(&[4, 0, 2, 4, 5], &device);
        let weight = Tensor::<1>::from_data(TensorData::new(vec![1.0f32, -2.0, 0.5, 3.0, 0.25], [5]), &device);
        let w = || Tensor::<1>::from_data(TensorData::new(values.clone(), [6]), &device).require_grad();
        let (ours_in, theirs_in) = (w(), w());
        let ours = select_by_one_hot(ours_in.clone(), positions());
        let theirs = theirs_in.clone().select(0, positions());
        assert_eq!(floats::<1>(ours.clone()), vec![7.0, 0.3, 2.5, 7.0, -0.4]);
        assert_eq!(floats::<1>(ours.clone()), floats::<1>(theirs.clone()));
        let (g_ours, g_theirs) = (
            (ours * weight.clone()).sum().backward(),
            (theirs * weight).sum().backward(),
        );
        let grad = |t: &Tensor<1>, g| floats::<1>(t.grad(g).unwrap());
        assert_eq!(grad(&ours_in, &g_ours), vec![-2.0, 0.0, 0.5, 0.0, 4.0, 0.25]);
        assert_eq!(grad(&ours_in, &g_ours), grad(&theirs_in, &g_theirs));
    }
}
