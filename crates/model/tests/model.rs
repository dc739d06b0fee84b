//! The whole network on small real-structured pairs: shapes and padding of a batch, and a
//! non-zero gradient of the total loss for every trainable parameter.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use superreg_data::pyramid::{Pyramid, PyramidConfig, build_pyramid, stack};
use superreg_geometry::overlap::overlap_masks;
use superreg_geometry::transform::Rigid;
use superreg_model::backbone::{BackboneConfig, BlockKind, LevelInput};
use superreg_model::loss::{LossConfig, Targets, losses};
use superreg_model::transformer::TransformerConfig;
use superreg_model::{Batch, HeadConfig, ModelConfig, training_device};

fn configs() -> (ModelConfig, PyramidConfig) {
    use BlockKind::*;
    let backbone = BackboneConfig {
        architecture: vec![Simple, ResnetB, ResnetBStrided, ResnetB],
        first_feats_dim: 16,
        first_subsampling_dl: 0.08,
        conv_radius: 2.75,
        kp_extent: 2.0,
        num_kernel_points: 15,
        seed: 0,
    };
    let pyramid = PyramidConfig {
        first_subsampling_dl: 0.08,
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
    };
    (
        ModelConfig {
            backbone,
            transformer,
            head: HeadConfig::default(),
            seed: 11,
        },
        pyramid,
    )
}

fn shape(n: usize, seed: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let f = i as f32 + seed;
            let (u, v) = ((f * 0.618_034).fract(), (f * 0.414_214).fract());
            let (t, p) = (u * std::f32::consts::TAU, v * std::f32::consts::PI);
            [t.cos() * p.sin(), t.sin() * p.sin() * 0.7, p.cos() * 0.5]
        })
        .collect()
}

fn to_batch(pyramids: &[&Pyramid], pairs: usize, device: &Device) -> Batch {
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

struct NoGrad<'a> {
    grads: &'a burn::tensor::Gradients,
    missing: Vec<String>,
    checked: usize,
}

impl ModuleVisitor for NoGrad<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.is_require_grad() {
            return; // frozen kernel points
        }
        self.checked += 1;
        let nonzero = param
            .val()
            .grad(self.grads)
            .is_some_and(|g| g.abs().sum().into_scalar::<f32>() > 0.0);
        if !nonzero {
            self.missing.push(format!("{:?} {:?}", param.id, param.val().dims()));
        }
    }
}

#[test]
fn forward_shapes_losses_and_gradients_reach_every_parameter() {
    let device = training_device();
    let (cfg, pcfg) = configs();
    let model = cfg.init(&device);
    let poses = [
        Rigid::from_euler_xyz(0.2, -0.1, 0.3),
        Rigid::from_euler_xyz(-0.3, 0.2, 0.1).compose(&Rigid::from_translation([0.1, 0.0, -0.1])),
    ];
    let srcs = [shape(600, 0.0), shape(450, 3.0)];
    let tgts: Vec<Vec<[f32; 3]>> = poses
        .iter()
        .map(|p| shape(520, 7.0).iter().map(|q| p.apply_f32(q)).collect())
        .collect();
    let pyr: Vec<Pyramid> = srcs
        .iter()
        .chain(&tgts)
        .map(|c| build_pyramid(c, &pcfg).unwrap())
        .collect();
    let batch = to_batch(&pyr.iter().collect::<Vec<_>>(), 2, &device);
    let out = model.forward(&batch);
    let last = pyr
        .iter()
        .map(|p| p.levels.last().unwrap().points.len())
        .collect::<Vec<_>>();
    assert_eq!(out.src.lengths, last[..2]);
    assert_eq!(out.tgt.lengths, last[2..]);
    let m = last[..2].iter().max().copied().unwrap();
    assert_eq!(out.src.feats.dims(), [2, m, 32]);
    assert_eq!(out.src.overlap_logits.dims(), [2, m]);
    assert_eq!(out.head.rotation.dims(), [2, 3, 3]);
    // Soft labels from the superpoints' overlap under the ground truth.
    let labels = |side: &superreg_model::model::Superpoints,
                  other: &superreg_model::model::Superpoints,
                  b: usize,
                  pose: &Rigid| {
        overlap_masks(&side.host_points(b), &other.host_points(b), pose, 0.2)
            .0
            .into_iter()
            .map(|o| o as u8 as f32)
            .collect::<Vec<f32>>()
    };
    let targets = Targets {
        poses: poses.to_vec(),
        src_overlap: (0..2).map(|b| labels(&out.src, &out.tgt, b, &poses[b])).collect(),
        tgt_overlap: (0..2)
            .map(|b| labels(&out.tgt, &out.src, b, &poses[b].inverse()))
            .collect(),
    };
    let lcfg = LossConfig {
        transform_weight: 1.0,
        feature_weight: 0.1,
        overlap_weight: 1.0,
        positive_radius: 0.2,
        negative_radius: 0.4,
    };
    let l = losses(&model.info_nce, &out, &targets, &lcfg);
    for (name, v) in [
        ("total", &l.total),
        ("transform", &l.transform),
        ("feature", &l.feature),
        ("overlap", &l.overlap_src),
    ] {
        let x = v.clone().into_scalar::<f32>();
        assert!(x.is_finite() && x > 0.0, "{name} loss {x}");
    }
    let grads = l.total.backward();
    let mut v = NoGrad {
        grads: &grads,
        missing: Vec::new(),
        checked: 0,
    };
    model.visit(&mut v);
    assert!(v.checked > 20, "{} parameters checked", v.checked);
    assert!(v.missing.is_empty(), "parameters without gradient: {:?}", v.missing);
}

/// The same seeded model and batch on wgpu and on ndarray give the same forward pass. Runs
/// where both backends are built (`--features wgpu`; CI uses a software Vulkan driver).
#[cfg(all(feature = "ndarray", feature = "wgpu"))]
#[test]
#[allow(deprecated)] // burn-ndarray is deprecated upstream; it is the reference here
fn wgpu_forward_matches_ndarray() {
    let (cfg, pcfg) = configs();
    let pose = Rigid::from_euler_xyz(0.2, -0.1, 0.3);
    let src = shape(600, 0.0);
    let tgt: Vec<[f32; 3]> = shape(520, 7.0).iter().map(|q| pose.apply_f32(q)).collect();
    let pyr = [build_pyramid(&src, &pcfg).unwrap(), build_pyramid(&tgt, &pcfg).unwrap()];
    let run = |device: &Device| {
        let out = cfg.init(device).forward(&to_batch(&[&pyr[0], &pyr[1]], 1, device));
        let host = |t: Tensor<3>| t.into_data().convert::<f32>().into_vec::<f32>().unwrap();
        (
            host(out.src.feats),
            host(out.tgt.feats),
            host(out.head.rotation),
            out.head
                .translation
                .into_data()
                .convert::<f32>()
                .into_vec::<f32>()
                .unwrap(),
        )
    };
    let gpu = run(&superreg_model::inference_device());
    let cpu = run(&Device::ndarray());
    let worst = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert_eq!(gpu.0.len(), cpu.0.len());
    assert!(gpu.0.iter().any(|&v| v != 0.0), "the wgpu features are all zero");
    let diffs = [
        ("source features", worst(&gpu.0, &cpu.0)),
        ("target features", worst(&gpu.1, &cpu.1)),
        ("rotations", worst(&gpu.2, &cpu.2)),
        ("translations", worst(&gpu.3, &cpu.3)),
    ];
    eprintln!("wgpu vs ndarray, largest differences: {diffs:?}");
    // Features are LayerNorm outputs (unit scale): f32 reduction order differs only.
    for (what, d) in diffs {
        assert!(d < 1e-4, "{what} differ by {d}");
    }
}
