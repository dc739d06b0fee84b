//! The whole network of the paper's Fig. 2: KPConv backbone -> projection -> sine encoding ->
//! transformer -> overlap logits and the registration head.
//!
//! A batch holds `B` pairs stacked as all sources first, then all targets (the reference's
//! convention); the superpoints of the last pyramid level are split back into padded
//! `[B, M', D]` and `[B, N', D]` tensors with their true lengths.

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor, TensorData};

use crate::backbone::{Backbone, BackboneConfig, Frames, KernelGeometry, LevelInput};
use crate::head::{HeadConfig, RegistrationHead};
use crate::info_nce::InfoNce;
use crate::output::{ModelOutput, Superpoints};
use crate::transformer::{PositionEncoding, Side, Transformer, TransformerConfig, sine_encoding};
use superreg_kernels::init::Seeder;
use superreg_kernels::precision::Precision;

#[derive(Debug, Clone, PartialEq)]
pub struct ModelConfig {
    pub backbone: BackboneConfig,
    pub kernels: KernelGeometry,
    pub transformer: TransformerConfig,
    pub head: HeadConfig,
    pub seed: u64,
    /// Of the backbone's, the transformer's and the correlation's matmuls (f32: every backend;
    /// a half type only where [`Precision::supported_on`] says so).
    pub precision: Precision,
}

impl ModelConfig {
    pub fn init(&self, device: &Device) -> RegistrationModel {
        let mut seeder = Seeder::new(self.seed);
        let d = self.transformer.d_model;
        // The backbone draws from a stream of its own, seeded by the model's first draw.
        let backbone = self
            .backbone
            .init(&self.kernels, &mut Seeder::new(seeder.next_seed()), device);
        // The seeder's draws keep their order: projection, transformer, overlap, InfoNCE.
        let feat_proj = seeder.linear(self.backbone.out_dim(), d, true, device);
        let transformer = self.transformer.init(&mut seeder, device);
        RegistrationModel {
            feat_proj,
            transformer,
            overlap: seeder.linear(d, 1, true, device),
            head: self.head.init(self.seed, device),
            info_nce: InfoNce::new(d, &mut seeder, device),
            backbone,
            d_model: d,
        }
        .with_precision(self.precision)
    }
}

#[derive(Module, Debug)]
pub struct RegistrationModel {
    pub backbone: Backbone,
    pub feat_proj: Linear,
    pub transformer: Transformer,
    /// Overlap logits per superpoint (BCE-with-logits in the loss; no double sigmoid).
    pub overlap: Linear,
    pub head: RegistrationHead,
    /// The feature loss's bilinear form: trained with the model, so it lives in its record.
    pub info_nce: InfoNce,
    pub d_model: usize,
}

/// A stacked batch of `pairs` pairs: pyramid levels of the sources then the targets.
#[derive(Debug, Clone)]
pub struct Batch {
    pub levels: Vec<LevelInput>,
    pub pairs: usize,
}

/// The backbone's superpoint features of clouds, each computed on its own
/// ([`RegistrationModel::features`]).
#[derive(Debug, Clone)]
pub struct CloudFeatures {
    /// `[superpoints of all the clouds, d_model]`, the clouds one after another.
    pub feats: Tensor<2>,
    /// Each cloud's superpoints (the coarsest level's points), in the same order.
    pub points: Vec<Vec<[f32; 3]>>,
}

impl CloudFeatures {
    /// Where each cloud's rows start.
    fn starts(&self) -> Vec<usize> {
        let mut acc = 0;
        self.points
            .iter()
            .map(|p| {
                acc += p.len();
                acc - p.len()
            })
            .collect()
    }

    /// The clouds at `indices`, in that order; an index may repeat (one target for many
    /// sources).
    pub fn select(&self, indices: &[usize]) -> CloudFeatures {
        let (starts, c) = (self.starts(), self.feats.dims()[1]);
        let rows = indices
            .iter()
            .map(|&i| {
                self.feats
                    .clone()
                    .slice([starts[i]..starts[i] + self.points[i].len(), 0..c])
            })
            .collect();
        CloudFeatures {
            feats: Tensor::cat(rows, 0),
            points: indices.iter().map(|&i| self.points[i].clone()).collect(),
        }
    }
}

/// Rows `[start, start + len)` of each segment, zero-padded to `max_len`, stacked.
fn pad_segments(x: &Tensor<2>, starts: &[usize], lengths: &[usize]) -> Tensor<3> {
    let c = x.dims()[1];
    let device = x.device();
    let max_len = lengths.iter().copied().max().unwrap_or(0);
    let rows: Vec<Tensor<2>> = starts
        .iter()
        .zip(lengths)
        .map(|(&s, &n)| {
            let seg = x.clone().slice([s..s + n, 0..c]);
            if n == max_len {
                seg
            } else {
                Tensor::cat(vec![seg, Tensor::zeros([max_len - n, c], &device)], 0)
            }
        })
        .collect();
    Tensor::stack(rows, 0)
}

/// Wall time of each stage of a forward pass (seconds), for `bench` and `eval`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    pub backbone: f64,
    pub transformer: f64,
    /// The whole registration head: `matching` (correlation, correspondences, filter) and
    /// `solve` (weighted Kabsch or RANSAC).
    pub head: f64,
    pub matching: f64,
    pub solve: f64,
}

impl RegistrationModel {
    /// The same weights with the matmuls in `precision` (an inference choice as much as a
    /// training one: a checkpoint trained in f32 runs in f16 and back).
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.backbone.precision = precision;
        self.transformer.precision = precision;
        self.head.precision = precision;
        self
    }

    pub fn forward(&self, batch: &Batch) -> ModelOutput {
        self.forward_timed(batch, None)
    }

    /// The forward pass; with `times`, each stage is synchronised and timed.
    pub fn forward_timed(&self, batch: &Batch, times: Option<&mut StageTimes>) -> ModelOutput {
        superreg_kernels::host::on_pool(|| self.forward_stages(batch, times))
    }

    fn forward_stages(&self, batch: &Batch, mut times: Option<&mut StageTimes>) -> ModelOutput {
        let clock = std::time::Instant::now();
        let all = self.cloud_features(&batch.levels);
        if let Some(st) = times.as_deref_mut() {
            superreg_kernels::host::sync(&all.feats);
            st.backbone = clock.elapsed().as_secs_f64();
        }
        let b = batch.pairs;
        let src = all.select(&(0..b).collect::<Vec<_>>());
        let tgt = all.select(&(b..2 * b).collect::<Vec<_>>());
        self.match_stages(&src, &tgt, times)
    }

    /// The first stage of a forward pass on its own: the backbone's superpoint features of
    /// every cloud of `levels` (stacked clouds, any number, unpaired). Each cloud's features
    /// depend on that cloud alone, so a cloud in many pairs (the target of every turned
    /// source, a scan of a map) is computed once and [`CloudFeatures::select`]ed.
    pub fn features(&self, levels: &[LevelInput]) -> CloudFeatures {
        superreg_kernels::host::on_pool(|| self.cloud_features(levels))
    }

    /// The rest of a forward pass from [`features`](Self::features): the pairs
    /// `(src[k], tgt[k])` through the transformer, the overlap head and the registration
    /// head. With `times`, the transformer and the head are synchronised and timed.
    pub fn match_features(
        &self,
        src: &CloudFeatures,
        tgt: &CloudFeatures,
        times: Option<&mut StageTimes>,
    ) -> ModelOutput {
        superreg_kernels::host::on_pool(|| self.match_stages(src, tgt, times))
    }

    fn cloud_features(&self, levels: &[LevelInput]) -> CloudFeatures {
        let last = levels.last().expect("a batch has at least one level");
        let feats = self.feat_proj.forward(self.backbone.forward(levels));
        let mut start = 0;
        let points = last
            .lengths
            .iter()
            .map(|&n| {
                start += n;
                last.host_points[start - n..start].to_vec()
            })
            .collect();
        CloudFeatures { feats, points }
    }

    /// One side of the pairs, padded: its transformer input, positions and lengths.
    fn side(&self, c: &CloudFeatures) -> (Side, Tensor<3>, Vec<usize>) {
        let lengths: Vec<usize> = c.points.iter().map(Vec::len).collect();
        let starts = c.starts();
        let device = c.feats.device();
        let flat: Vec<f32> = c.points.iter().flatten().flatten().copied().collect();
        let total = lengths.iter().sum();
        let points = Tensor::<2>::from_data(TensorData::new(flat, [total, 3]), &device);
        let p = pad_segments(&points, &starts, &lengths);
        let side = Side {
            // Absolute coordinates turn with the cloud: invariant features go without.
            pos: match (self.backbone.frames, self.transformer.encoding) {
                (Frames::Global, PositionEncoding::Sine) => {
                    sine_encoding(p.clone() * self.transformer.encoding_scale, self.d_model)
                }
                (Frames::Local, _) | (_, PositionEncoding::None) => {
                    let [bb, n, _] = p.dims();
                    Tensor::zeros([bb, n, self.d_model], &p.device())
                }
            },
            feats: pad_segments(&c.feats, &starts, &lengths),
            lengths: lengths.clone(),
        };
        (side, p, lengths)
    }

    fn match_stages(
        &self,
        src: &CloudFeatures,
        tgt: &CloudFeatures,
        mut times: Option<&mut StageTimes>,
    ) -> ModelOutput {
        assert_eq!(src.points.len(), tgt.points.len(), "as many sources as targets");
        let mut clock = std::time::Instant::now();
        let mut lap = |t: &mut Option<&mut StageTimes>, f: fn(&mut StageTimes) -> &mut f64| {
            if let Some(st) = t.as_deref_mut() {
                *f(st) = clock.elapsed().as_secs_f64();
                clock = std::time::Instant::now();
            }
        };
        let (s, sp, sl) = self.side(src);
        let (t, tp, tl) = self.side(tgt);
        let (sh, th) = (src.points.clone(), tgt.points.clone());
        let (fs, ft) = self.transformer.forward(s, t);
        if times.is_some() {
            superreg_kernels::host::sync(&ft);
        }
        lap(&mut times, |t| &mut t.transformer);
        let logits = |f: &Tensor<3>| {
            let [bb, m, _] = f.dims();
            self.overlap.forward(f.clone()).reshape([bb, m])
        };
        let (ls, lt) = (logits(&fs), logits(&ft));
        let probability = |l: &Tensor<2>| burn::tensor::activation::sigmoid(l.clone());
        let head = self.head.forward(
            fs.clone(),
            ft.clone(),
            &sp,
            &tp,
            [&sl, &tl],
            [&probability(&ls), &probability(&lt)],
            times.is_some(),
        );
        if times.is_some() {
            superreg_kernels::host::sync(&head.rotation);
        }
        lap(&mut times, |t| &mut t.head);
        if let Some(st) = times {
            st.matching = head.matching_seconds;
            st.solve = (st.head - head.matching_seconds).max(0.0);
        }
        ModelOutput {
            src: Superpoints {
                overlap_logits: ls,
                points: sp,
                feats: fs,
                lengths: sl,
                host: sh,
            },
            tgt: Superpoints {
                overlap_logits: lt,
                points: tp,
                feats: ft,
                lengths: tl,
                host: th,
            },
            head,
        }
    }
}
