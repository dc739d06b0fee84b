//! Shared by the whole-network tests: a small seeded model, two real-structured pairs, their
//! batch, ground truth and losses.
#![allow(dead_code)] // each test binary uses its own part

use burn::tensor::Device;
use superreg_data::pyramid::{Pyramid, PyramidConfig, build_pyramid, stack};
use superreg_geometry::overlap::overlap_masks;
use superreg_geometry::transform::Rigid;
use superreg_model::backbone::{BackboneConfig, BlockKind, KernelGeometry, LevelInput};
use superreg_model::loss::{LossConfig, Losses, Radii, Targets, losses};
use superreg_model::output::{ModelOutput, Superpoints};
use superreg_model::transformer::TransformerConfig;
use superreg_model::{Batch, HeadConfig, ModelConfig, RegistrationModel};

pub fn configs() -> (ModelConfig, PyramidConfig) {
    use BlockKind::*;
    let backbone = BackboneConfig {
        architecture: vec![Simple, ResnetB, ResnetBStrided, ResnetB],
        first_feats_dim: 16,
        num_kernel_points: 15,
        frames: Default::default(),
    };
    let kernels = KernelGeometry {
        first_subsampling_dl: 0.08,
        conv_radius: 2.75,
        kp_extent: 2.0,
    };
    let pyramid = PyramidConfig {
        first_subsampling_dl: 0.08,
        auto_points: None,
        voxelize_input: false,
        num_levels: backbone.num_levels(),
        conv_radius: 2.75,
        neighborhood_limits: vec![25, 25],
    };
    let transformer = TransformerConfig {
        d_model: 32,
        heads: 4,
        d_ff: 64,
        layers: 2,
        ..TransformerConfig::default()
    };
    (
        ModelConfig {
            backbone,
            kernels,
            transformer,
            head: HeadConfig::default(),
            seed: 11,
            precision: Default::default(),
        },
        pyramid,
    )
}

pub fn shape(n: usize, seed: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let f = i as f32 + seed;
            let (u, v) = ((f * 0.618_034).fract(), (f * 0.414_214).fract());
            let (t, p) = (u * std::f32::consts::TAU, v * std::f32::consts::PI);
            [t.cos() * p.sin(), t.sin() * p.sin() * 0.7, p.cos() * 0.5]
        })
        .collect()
}

pub fn to_batch(pyramids: &[&Pyramid], pairs: usize, device: &Device) -> Batch {
    let stacked = stack(pyramids);
    let levels = stacked
        .iter()
        .enumerate()
        .map(|(l, s)| {
            let next = stacked.get(l + 1).map_or(0, |x| x.len());
            LevelInput::new(
                &s.points,
                &s.neighbors,
                s.neighbor_limit,
                s.pools.as_deref().map(|p| (p, next)),
                s.lengths.clone(),
                device,
            )
        })
        .collect();
    Batch { levels, pairs }
}

/// Two pairs (600 / 450 source points, 520 target points) under known poses, as pyramids.
pub fn two_pairs(pcfg: &PyramidConfig) -> (Vec<Pyramid>, Vec<Rigid>) {
    let poses = vec![
        Rigid::from_euler_xyz(0.2, -0.1, 0.3),
        Rigid::from_euler_xyz(-0.3, 0.2, 0.1).compose(&Rigid::from_translation([0.1, 0.0, -0.1])),
    ];
    let srcs = [shape(600, 0.0), shape(450, 3.0)];
    let tgts: Vec<Vec<[f32; 3]>> = poses
        .iter()
        .map(|p| shape(520, 7.0).iter().map(|q| p.apply_f32(q)).collect())
        .collect();
    let pyr = srcs
        .iter()
        .chain(&tgts)
        .map(|c| build_pyramid(c, pcfg).unwrap())
        .collect();
    (pyr, poses)
}

/// Ground truth of a forward pass: the poses and soft overlap labels of the superpoints.
pub fn targets(out: &ModelOutput, poses: &[Rigid]) -> Targets {
    let labels = |side: &Superpoints, other: &Superpoints, b: usize, pose: &Rigid| {
        overlap_masks(&side.host_points(b), &other.host_points(b), pose, 0.2)
            .0
            .into_iter()
            .map(|o| o as u8 as f32)
            .collect::<Vec<f32>>()
    };
    let n = poses.len();
    Targets {
        poses: poses.to_vec(),
        src_overlap: (0..n).map(|b| labels(&out.src, &out.tgt, b, &poses[b])).collect(),
        tgt_overlap: (0..n)
            .map(|b| labels(&out.tgt, &out.src, b, &poses[b].inverse()))
            .collect(),
    }
}

/// The paper's loss weights at this test's scale.
pub fn loss_of(model: &RegistrationModel, out: &ModelOutput, poses: &[Rigid]) -> Losses {
    let radii = Radii {
        positive: 0.2,
        negative: 0.4,
    };
    losses(
        &model.info_nce,
        out,
        &targets(out, poses),
        &LossConfig::default(),
        radii,
        model.head.config.matcher.scale_for(out.src.feats.dims()[2]),
    )
}
