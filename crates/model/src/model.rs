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
use crate::transformer::{Side, Transformer, TransformerConfig, sine_encoding};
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
        let mut clock = std::time::Instant::now();
        let mut lap = |t: &mut Option<&mut StageTimes>, f: fn(&mut StageTimes) -> &mut f64| {
            if let Some(st) = t.as_deref_mut() {
                *f(st) = clock.elapsed().as_secs_f64();
                clock = std::time::Instant::now();
            }
        };
        let last = batch.levels.last().expect("a batch has at least one level");
        let feats = self.feat_proj.forward(self.backbone.forward(&batch.levels));
        if times.is_some() {
            superreg_kernels::host::sync(&feats);
        }
        lap(&mut times, |t| &mut t.backbone);
        let points = Tensor::<2>::from_data(
            TensorData::new(
                last.host_points.iter().flatten().copied().collect::<Vec<f32>>(),
                [last.host_points.len(), 3],
            ),
            &last.device,
        );
        let b = batch.pairs;
        let mut starts = Vec::with_capacity(2 * b);
        let mut acc = 0;
        for &l in &last.lengths {
            starts.push(acc);
            acc += l;
        }
        let side = |range: std::ops::Range<usize>| {
            let (st, ln) = (&starts[range.clone()], &last.lengths[range]);
            let p = pad_segments(&points, st, ln);
            let f = pad_segments(&feats, st, ln);
            let host: Vec<Vec<[f32; 3]>> = st
                .iter()
                .zip(ln)
                .map(|(&s, &n)| last.host_points[s..s + n].to_vec())
                .collect();
            (
                Side {
                    // Absolute coordinates turn with the cloud: invariant features go without.
                    pos: match self.backbone.frames {
                        Frames::Global => sine_encoding(p.clone(), self.d_model),
                        Frames::Local => {
                            let [bb, n, _] = p.dims();
                            Tensor::zeros([bb, n, self.d_model], &p.device())
                        }
                    },
                    feats: f,
                    lengths: ln.to_vec(),
                },
                p,
                ln.to_vec(),
                host,
            )
        };
        let (s, sp, sl, sh) = side(0..b);
        let (t, tp, tl, th) = side(b..2 * b);
        let (fs, ft) = self.transformer.forward(s, t);
        if times.is_some() {
            superreg_kernels::host::sync(&ft);
        }
        lap(&mut times, |t| &mut t.transformer);
        let logits = |f: &Tensor<3>| {
            let [bb, m, _] = f.dims();
            self.overlap.forward(f.clone()).reshape([bb, m])
        };
        let head = self
            .head
            .forward(fs.clone(), ft.clone(), &sp, &tp, [&sl, &tl], times.is_some());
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
                overlap_logits: logits(&fs),
                points: sp,
                feats: fs,
                lengths: sl,
                host: sh,
            },
            tgt: Superpoints {
                overlap_logits: logits(&ft),
                points: tp,
                feats: ft,
                lengths: tl,
                host: th,
            },
            head,
        }
    }
}
