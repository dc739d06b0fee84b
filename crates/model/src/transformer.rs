//! Feature enhancement: the sine position encoding of superpoint coordinates and a stack of
//! pre-norm layers of self-attention (each cloud), cross-attention (both clouds, from the
//! post-self-attention states) and a ReLU feed-forward, shared by both clouds, then a final
//! LayerNorm. The encoding is added to queries, keys and values.

mod attention;
mod feed_forward;

pub use attention::{Attention, AttentionConfig};
pub use feed_forward::{FeedForward, FeedForwardConfig};

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig};
use burn::tensor::{Device, Tensor, TensorData};

use superreg_kernels::init::Seeder;
use superreg_kernels::layer_norm::{EPSILON, layer_norm};
use superreg_kernels::precision::Precision;

/// `PositionEmbeddingCoordsSine(3, d)`: per axis `f = d / 3 / 2 * 2` features
/// `[sin(x / t_0), cos(x / t_1), sin(x / t_2), ...]` with `t_k = 10000^(2 floor(k / 2) / f)`
/// of the coordinates scaled by 2 pi, axes concatenated x | y | z, zero-padded to `d`.
pub fn sine_encoding(xyz: Tensor<3>, d_model: usize) -> Tensor<3> {
    let [b, n, _] = xyz.dims();
    let f = d_model / 3 / 2 * 2;
    let device = xyz.device();
    let inv_t: Vec<f32> = (0..f)
        .map(|k| 1.0 / 10000f64.powf(2.0 * (k / 2) as f64 / f as f64) as f32)
        .collect();
    let inv_t = Tensor::<1>::from_data(TensorData::new(inv_t, [f]), &device).reshape([1, 1, 1, f]);
    let even: Vec<f32> = (0..f).map(|k| if k % 2 == 0 { 1.0 } else { 0.0 }).collect();
    let even = Tensor::<1>::from_data(TensorData::new(even, [f]), &device).reshape([1, 1, 1, f]);
    let angles = (xyz * std::f64::consts::TAU).unsqueeze_dim::<4>(3) * inv_t; // [B, N, 3, f]
    let odd = even.clone().neg().add_scalar(1.0);
    let enc = (angles.clone().sin() * even + angles.cos() * odd).reshape([b, n, 3 * f]);
    let pad = d_model - 3 * f;
    if pad == 0 {
        enc
    } else {
        Tensor::cat(vec![enc, Tensor::zeros([b, n, pad], &device)], 2)
    }
}

/// What the transformer adds to its queries, keys and values (`model.position_encoding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionEncoding {
    /// The paper's [`sine_encoding`] of each superpoint's coordinates in its cloud's frame.
    #[default]
    Sine,
    /// Nothing: the features alone (what local frames imply, since absolute coordinates turn
    /// with the cloud).
    None,
}

/// The transformer's keys of a config's `[model]` section; keys left out take the paper's
/// values (d = 256, 8 heads, 1024 hidden, 6 layers, the sine encoding).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TransformerConfig {
    pub d_model: usize,
    pub heads: usize,
    /// The feed-forward's hidden width.
    pub d_ff: usize,
    #[serde(rename = "transformer_layers")]
    pub layers: usize,
    pub position_encoding: PositionEncoding,
    /// Multiplies the coordinates before the sine encoding (the reference's `scale` over its
    /// 2 pi): above 1 the encoding's shortest wavelength, one model unit, shrinks by it.
    pub position_scale: f64,
}

impl Default for TransformerConfig {
    fn default() -> Self {
        Self {
            d_model: 256,
            heads: 8,
            d_ff: 1024,
            layers: 6,
            position_encoding: PositionEncoding::Sine,
            position_scale: 1.0,
        }
    }
}

impl TransformerConfig {
    /// Whole heads; the error names the key (`model.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        if !(self.position_scale.is_finite() && self.position_scale > 0.0) {
            return Err(format!(
                "model.position_scale: must be a positive number, got {}",
                self.position_scale
            ));
        }
        if self.d_model == 0 || self.heads == 0 || !self.d_model.is_multiple_of(self.heads) {
            return Err(format!(
                "model.d_model: {} must be a positive multiple of model.heads ({})",
                self.d_model, self.heads
            ));
        }
        Ok(())
    }

    pub fn init(&self, seeder: &mut Seeder, device: &Device) -> Transformer {
        let attention = AttentionConfig {
            d_model: self.d_model,
            heads: self.heads,
        };
        let feed_forward = FeedForwardConfig {
            d_model: self.d_model,
            d_ff: self.d_ff,
        };
        let norm = || LayerNormConfig::new(self.d_model).with_epsilon(EPSILON).init(device);
        let layers = (0..self.layers)
            .map(|_| CrossLayer {
                self_attn: attention.init(seeder, device),
                cross_attn: attention.init(seeder, device),
                norm1: norm(),
                norm2: norm(),
                norm3: norm(),
                feed_forward: feed_forward.init(seeder, device),
            })
            .collect();
        Transformer {
            layers,
            norm: norm(),
            precision: Precision::F32,
            encoding: self.position_encoding,
            encoding_scale: self.position_scale,
        }
    }
}

#[derive(Module, Debug)]
pub struct CrossLayer {
    pub self_attn: Attention,
    pub cross_attn: Attention,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
    pub norm3: LayerNorm,
    pub feed_forward: FeedForward,
}

/// One side of a pair batch: padded features, their encoding and each pair's true length.
#[derive(Debug, Clone)]
pub struct Side {
    pub feats: Tensor<3>,
    pub pos: Tensor<3>,
    pub lengths: Vec<usize>,
}

impl CrossLayer {
    fn forward(&self, s: Side, t: Side, p: Precision) -> (Side, Side) {
        let sa = |x: &Side| {
            let h = layer_norm(&self.norm1, x.feats.clone(), Some(x.pos.clone()));
            self.self_attn.forward(h.clone(), h, &x.lengths, x.feats.clone(), p)
        };
        let s1 = sa(&s);
        let t1 = sa(&t);
        let hs = layer_norm(&self.norm2, s1.clone(), Some(s.pos.clone()));
        let ht = layer_norm(&self.norm2, t1.clone(), Some(t.pos.clone()));
        let s2 = self.cross_attn.forward(hs.clone(), ht.clone(), &t.lengths, s1, p);
        let t2 = self.cross_attn.forward(ht, hs, &s.lengths, t1, p);
        let ff = |x: Tensor<3>| {
            self.feed_forward
                .forward(layer_norm(&self.norm3, x.clone(), None), x, p)
        };
        (Side { feats: ff(s2), ..s }, Side { feats: ff(t2), ..t })
    }
}

#[derive(Module, Debug)]
pub struct Transformer {
    pub layers: Vec<CrossLayer>,
    pub norm: LayerNorm,
    /// Of the linear layers' and the attention's matmuls.
    #[module(skip)]
    pub precision: Precision,
    #[module(skip)]
    pub encoding: PositionEncoding,
    #[module(skip)]
    pub encoding_scale: f64,
}

impl Transformer {
    /// Conditions each cloud's features on the other's; returns the enhanced features.
    pub fn forward(&self, mut s: Side, mut t: Side) -> (Tensor<3>, Tensor<3>) {
        for layer in &self.layers {
            (s, t) = layer.forward(s, t, self.precision);
        }
        (
            layer_norm(&self.norm, s.feats, None),
            layer_norm(&self.norm, t.feats, None),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sine_encoding_layout() {
        let device = crate::inference_device();
        let xyz = Tensor::<3>::from_data(TensorData::new(vec![0.1f32, -0.2, 0.3], [1, 1, 3]), &device);
        let e: Vec<f32> = superreg_kernels::host::floats(sine_encoding(xyz, 256));
        assert_eq!(e.len(), 256);
        let f = 84;
        for (axis, v) in [0.1f64, -0.2, 0.3].into_iter().enumerate() {
            for k in 0..f {
                let t = 10000f64.powf(2.0 * (k / 2) as f64 / f as f64);
                let a = v * std::f64::consts::TAU / t;
                let want = if k % 2 == 0 { a.sin() } else { a.cos() };
                assert!((e[axis * f + k] as f64 - want).abs() < 1e-5, "axis {axis} k {k}");
            }
        }
        assert!(e[252..].iter().all(|&v| v == 0.0));
    }

    /// The encoding's keys are checked by name.
    #[test]
    fn a_position_scale_must_be_positive() {
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let cfg = TransformerConfig {
                position_scale: bad,
                ..Default::default()
            };
            let e = cfg.validate().unwrap_err();
            assert!(e.starts_with("model.position_scale:"), "{e}");
        }
        assert!(TransformerConfig::default().validate().is_ok());
    }
}
