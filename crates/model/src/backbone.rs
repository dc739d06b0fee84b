//! The KPConv encoder: blocks from a config list (`simple`, `resnetb`, `resnetb_strided`,
//! `unary`), instance norm per cloud without affine parameters, LeakyReLU 0.1, and the
//! channel rule of KPConv's encoder (`simple` outputs half the current width; each strided
//! block doubles the width of the blocks after it).

use std::sync::{Arc, OnceLock};

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor, TensorData};

use superreg_geometry::frames::Frame;

use crate::kpconv::{KpConv, KpConvConfig, Neighbourhood, SHADOW_COORDINATE};
use superreg_kernels::backend::uses_host_kernels;
use superreg_kernels::gather::RowGather;
use superreg_kernels::init::Seeder;
use superreg_kernels::instance_norm::instance_norm;
use superreg_kernels::pool::{PoolGeometry, device_max_pool, max_pool};
use superreg_kernels::precision::{Precision, linear};

const SLOPE: f64 = 0.1;

/// Rigid kernel points per KPConv (every reference config: method-notes §1).
pub const DEFAULT_KERNEL_POINTS: usize = 15;

/// A KPConv block by its config name (`model.architecture`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BlockKind {
    #[serde(rename = "simple")]
    Simple,
    #[serde(rename = "resnetb")]
    ResnetB,
    #[serde(rename = "resnetb_strided")]
    ResnetBStrided,
    #[serde(rename = "unary")]
    Unary,
}

/// The encoder's keys of a config's `[model]` section (the transformer's sit beside them).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BackboneConfig {
    /// KPConv blocks: `simple`, `resnetb`, `resnetb_strided`, `unary`.
    pub architecture: Vec<BlockKind>,
    /// The width the channel rule starts from (`simple` outputs half of it).
    pub first_feats_dim: usize,
    #[serde(default = "default_kernel_points")]
    pub num_kernel_points: usize,
    /// The axes the convolutions read their neighbours' offsets in; not a key of its own
    /// here: the training config's `model.frames` decides it (with the data, for `"auto"`).
    #[serde(skip)]
    pub frames: Frames,
}

/// The axes a convolution reads its neighbours' offsets in (`model.frames`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Frames {
    /// The cloud's own (KPConv's): the features change when the cloud turns, so the network
    /// learns the turns its training pairs show it.
    #[default]
    Global,
    /// Each point's local reference frame ([`superreg_geometry::frames`]): the backbone's
    /// features stay the same when the cloud turns, for views that can be turned any way
    /// (objects); the model then leaves out the position encoding of absolute coordinates.
    Local,
}

fn default_kernel_points() -> usize {
    DEFAULT_KERNEL_POINTS
}

/// Where the kernels sit: the pyramid's level-0 grid and the radii in multiples of each
/// level's grid. Taken from a config's `[preprocessing]`, which the pyramid reads too.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KernelGeometry {
    /// The level-0 grid in model units (level `l` uses [`superreg_geometry::voxel::level_grid`]).
    pub first_subsampling_dl: f64,
    /// The neighbourhood radius.
    pub conv_radius: f64,
    /// The kernel points' influence extent.
    pub kp_extent: f64,
}

impl BackboneConfig {
    /// The checks of `[model]`'s encoder keys; the error names the key (`model.<key>`).
    pub fn validate(&self) -> Result<(), String> {
        if self.architecture.first() != Some(&BlockKind::Simple) {
            return Err("model.architecture: must start with `simple` (the first block convolves the input)".into());
        }
        if self.first_feats_dim < 8 || !self.first_feats_dim.is_multiple_of(8) {
            return Err(format!(
                "model.first_feats_dim: must be a positive multiple of 8, got {}",
                self.first_feats_dim
            ));
        }
        if self.num_kernel_points == 0 {
            return Err("model.num_kernel_points: must be at least 1".into());
        }
        Ok(())
    }

    /// Levels the architecture visits (one more than its strided blocks).
    pub fn num_levels(&self) -> usize {
        1 + self
            .architecture
            .iter()
            .filter(|b| **b == BlockKind::ResnetBStrided)
            .count()
    }

    /// Width of the backbone's output features.
    pub fn out_dim(&self) -> usize {
        self.plan().last().map_or(1, |b| b.out_dim)
    }

    fn plan(&self) -> Vec<BlockPlan> {
        let (mut level, mut in_dim, mut out_dim) = (0, 1, self.first_feats_dim);
        self.architecture
            .iter()
            .map(|&kind| {
                let produced = if kind == BlockKind::Simple {
                    out_dim / 2
                } else {
                    out_dim
                };
                let plan = BlockPlan {
                    kind,
                    level,
                    in_dim,
                    out_dim: produced,
                };
                in_dim = produced;
                if kind == BlockKind::ResnetBStrided {
                    level += 1;
                    out_dim *= 2;
                }
                plan
            })
            .collect()
    }

    /// The backbone with its kernels placed by `geometry` and its weights drawn from `seeder`.
    pub fn init(&self, geometry: &KernelGeometry, seeder: &mut Seeder, device: &Device) -> Backbone {
        let blocks = self
            .plan()
            .into_iter()
            .map(|p| p.init(self, geometry, seeder, device))
            .collect();
        Backbone {
            blocks,
            precision: Precision::F32,
            frames: self.frames,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct BlockPlan {
    kind: BlockKind,
    level: usize,
    in_dim: usize,
    out_dim: usize,
}

impl BlockPlan {
    fn init(&self, cfg: &BackboneConfig, geometry: &KernelGeometry, seeder: &mut Seeder, device: &Device) -> Block {
        let seed = seeder.next_seed();
        let dl = superreg_geometry::voxel::level_grid(geometry.first_subsampling_dl, self.level);
        let conv = |i: usize, o: usize| {
            KpConvConfig {
                in_channels: i,
                out_channels: o,
                num_kernel_points: cfg.num_kernel_points,
                radius: geometry.conv_radius * dl,
                extent: geometry.kp_extent * dl,
                seed,
            }
            .init(device)
        };
        let (i, o, level) = (self.in_dim, self.out_dim, self.level);
        match self.kind {
            BlockKind::Simple => Block::Simple(SimpleBlock {
                level,
                conv: conv(i, o),
            }),
            BlockKind::Unary => Block::Unary(UnaryBlock {
                level,
                linear: seeder.linear(i, o, false, device),
            }),
            BlockKind::ResnetB | BlockKind::ResnetBStrided => {
                let q = o / 4;
                Block::Resnet(ResnetBlock {
                    level,
                    strided: self.kind == BlockKind::ResnetBStrided,
                    unary1: (i != q).then(|| seeder.linear(i, q, false, device)),
                    conv: conv(q, q),
                    unary2: seeder.linear(q, o, false, device),
                    shortcut: (i != o).then(|| seeder.linear(i, o, false, device)),
                })
            }
        }
    }
}

/// One level of a stacked batch. Positions and neighbourhoods need no gradient. The host
/// copies serve the fused host kernels (burn-ndarray) and the losses' ground truth; on the
/// Cube backends the same geometry is also uploaded here, once per batch, for the composed
/// device path ([`DeviceLevel`]).
#[derive(Debug, Clone)]
pub struct LevelInput {
    pub device: Device,
    /// Points per cloud.
    pub lengths: Vec<usize>,
    pub host_points: Vec<[f32; 3]>,
    pub host_neighbors: Vec<u32>,
    /// Into this level from the next level's points; `None` on the last level.
    pub pool: Option<Arc<PoolGeometry>>,
    pub limit: usize,
    /// The geometry on the device, where the device path runs.
    pub on_device: Option<DeviceLevel>,
    /// This level's local frames, made on the first convolution that reads them.
    frames: OnceLock<Vec<Frame>>,
    /// The same `[N, 3, 3]` on the device.
    device_frames: OnceLock<Tensor<3>>,
}

/// A level's geometry on the device.
#[derive(Debug, Clone)]
pub struct DeviceLevel {
    /// `[N + 1, 3]`: the points, then the shadow point (beyond every kernel's reach).
    pub points: Tensor<2>,
    /// `[N * limit]` neighbour indices (`N` = empty), with their inverse lists.
    pub neighbors: RowGather,
    /// `[next * limit]` pooling indices into this level, on all but the last level.
    pub pool: Option<RowGather>,
}

impl LevelInput {
    pub fn new(
        points: &[[f32; 3]],
        neighbors: &[u32],
        limit: usize,
        pools: Option<(&[u32], usize)>,
        lengths: Vec<usize>,
        device: &Device,
    ) -> Self {
        let on_device = (!uses_host_kernels(device)).then(|| {
            let mut xyz: Vec<f32> = points.iter().flatten().copied().collect();
            xyz.extend([SHADOW_COORDINATE; 3]);
            DeviceLevel {
                points: Tensor::from_data(TensorData::new(xyz, [points.len() + 1, 3]), device),
                neighbors: RowGather::new(neighbors, points.len(), device),
                pool: pools.map(|(p, _)| RowGather::new(p, points.len(), device)),
            }
        });
        LevelInput {
            device: device.clone(),
            lengths,
            host_points: points.to_vec(),
            host_neighbors: neighbors.to_vec(),
            pool: pools.map(|(p, rows)| {
                Arc::new(PoolGeometry {
                    neighbors: p.to_vec(),
                    queries: rows,
                    limit,
                    supports: points.len(),
                })
            }),
            limit,
            on_device,
            frames: OnceLock::new(),
            device_frames: OnceLock::new(),
        }
    }

    /// This level's local frames, from its own neighbourhoods.
    pub fn local_frames(&self) -> &[Frame] {
        self.frames.get_or_init(|| {
            superreg_geometry::frames::local_frames(
                &self.host_points,
                &self.host_points,
                &self.host_neighbors,
                self.limit,
            )
        })
    }

    fn device_frames(&self) -> Tensor<3> {
        self.device_frames
            .get_or_init(|| {
                let v: Vec<f32> = self.local_frames().iter().flatten().copied().collect();
                Tensor::from_data(TensorData::new(v, [self.len(), 3, 3]), &self.device)
            })
            .clone()
    }

    fn len(&self) -> usize {
        self.host_points.len()
    }

    /// This level's own neighbourhoods (`query = None`) or the pooling ones from the next
    /// level's points into this one; with local frames, those of the query points (a strided
    /// convolution's queries take the frames of their own level).
    fn site<'a>(&'a self, query: Option<&'a LevelInput>, frames: Frames) -> Neighbourhood<'a> {
        let pool = || self.pool.as_ref().expect("a strided block needs pooling neighbours");
        let local = frames == Frames::Local;
        let queries = query.unwrap_or(self);
        match (&self.on_device, query) {
            (Some(d), None) => Neighbourhood::Device {
                query: d.points.clone().slice([0..self.len(), 0..3]),
                support: d.points.clone(),
                neighbors: d.neighbors.clone(),
                limit: self.limit,
                frames: local.then(|| queries.device_frames()),
            },
            (Some(d), Some(next)) => Neighbourhood::Device {
                query: next
                    .on_device
                    .as_ref()
                    .expect("levels share a device")
                    .points
                    .clone()
                    .slice([0..next.len(), 0..3]),
                support: d.points.clone(),
                neighbors: d.pool.clone().expect("a strided block needs pooling neighbours"),
                limit: self.limit,
                frames: local.then(|| queries.device_frames()),
            },
            (None, None) => Neighbourhood::Host {
                query: &self.host_points,
                support: &self.host_points,
                neighbors: &self.host_neighbors,
                limit: self.limit,
                frames: local.then(|| queries.local_frames()),
            },
            (None, Some(next)) => Neighbourhood::Host {
                query: &next.host_points,
                support: &self.host_points,
                neighbors: &pool().neighbors,
                limit: self.limit,
                frames: local.then(|| queries.local_frames()),
            },
        }
    }

    /// Max over the pooling neighbours into the next level.
    fn max_pool(&self, features: Tensor<2>) -> Tensor<2> {
        match &self.on_device {
            Some(d) => device_max_pool(
                features,
                d.pool.as_ref().expect("a strided block needs pooling neighbours"),
                self.limit,
            ),
            None => max_pool(
                features,
                self.pool.clone().expect("a strided block needs pooling neighbours"),
            ),
        }
    }
}

/// Instance norm and LeakyReLU.
fn norm_act(x: Tensor<2>, lengths: &[usize]) -> Tensor<2> {
    instance_norm(x, lengths, None, Some(SLOPE))
}

/// A KPConv block: one module per kind, in burn-nn's module-enum shape (the record names the
/// variant, so what a checkpoint holds does not hang on a declaration order).
// A backbone holds a handful of blocks: the size difference of the variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Block {
    Simple(SimpleBlock),
    Unary(UnaryBlock),
    Resnet(ResnetBlock),
}

impl Block {
    fn forward(&self, x: Tensor<2>, levels: &[LevelInput], p: Precision, frames: Frames) -> Tensor<2> {
        match self {
            Block::Simple(b) => b.forward(x, levels, p, frames),
            Block::Unary(b) => b.forward(x, levels, p),
            Block::Resnet(b) => b.forward(x, levels, p, frames),
        }
    }
}

/// KPConv, instance norm and LeakyReLU (the first block, on the input features).
#[derive(Module, Debug)]
pub struct SimpleBlock {
    pub level: usize,
    pub conv: KpConv,
}

impl SimpleBlock {
    fn forward(&self, x: Tensor<2>, levels: &[LevelInput], p: Precision, frames: Frames) -> Tensor<2> {
        let lv = &levels[self.level];
        norm_act(self.conv.forward(x, lv.site(None, frames), p), &lv.lengths)
    }
}

/// A linear layer, instance norm and LeakyReLU.
#[derive(Module, Debug)]
pub struct UnaryBlock {
    pub level: usize,
    pub linear: Linear,
}

impl UnaryBlock {
    fn forward(&self, x: Tensor<2>, levels: &[LevelInput], p: Precision) -> Tensor<2> {
        norm_act(linear(&self.linear, x, p), &levels[self.level].lengths)
    }
}

/// The bottleneck: unary to a quarter of the width, KPConv, unary back up, plus a shortcut
/// (a unary where the widths differ). Strided, the convolution reads this level and writes the
/// next one, and the shortcut max-pools into it.
#[derive(Module, Debug)]
pub struct ResnetBlock {
    pub level: usize,
    pub strided: bool,
    pub unary1: Option<Linear>,
    pub conv: KpConv,
    pub unary2: Linear,
    pub shortcut: Option<Linear>,
}

impl ResnetBlock {
    fn forward(&self, x: Tensor<2>, levels: &[LevelInput], p: Precision, frames: Frames) -> Tensor<2> {
        let lv = &levels[self.level];
        let y = match &self.unary1 {
            Some(u) => norm_act(linear(u, x.clone(), p), &lv.lengths),
            None => x.clone(),
        };
        let (y, lengths, sc) = if self.strided {
            let next = &levels[self.level + 1];
            (
                self.conv.forward(y, lv.site(Some(next), frames), p),
                &next.lengths,
                lv.max_pool(x),
            )
        } else {
            (self.conv.forward(y, lv.site(None, frames), p), &lv.lengths, x)
        };
        let sc = match &self.shortcut {
            Some(s) => instance_norm(linear(s, sc, p), lengths, None, None),
            None => sc,
        };
        instance_norm(
            linear(&self.unary2, norm_act(y, lengths), p),
            lengths,
            Some(sc),
            Some(SLOPE),
        )
    }
}

#[derive(Module, Debug)]
pub struct Backbone {
    pub blocks: Vec<Block>,
    /// Of the convolutions' and the linear layers' matmuls.
    #[module(skip)]
    pub precision: Precision,
    #[module(skip)]
    pub frames: Frames,
}

impl Backbone {
    /// Features of the last level's points, `[N_last, out_dim]`, from `ones` input features.
    pub fn forward(&self, levels: &[LevelInput]) -> Tensor<2> {
        let mut x = Tensor::ones([levels[0].host_points.len(), 1], &levels[0].device);
        for b in &self.blocks {
            x = b.forward(x, levels, self.precision, self.frames);
        }
        x
    }
}
