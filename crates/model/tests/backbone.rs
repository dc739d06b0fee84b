//! The KPConv backbone on real pyramids: channel plan, translation invariance and
//! independence from the input order.

use burn::tensor::Tensor;
use superreg_data::pyramid::{PyramidConfig, build_pyramid, stack};
use superreg_model::backbone::{BackboneConfig, BlockKind, KernelGeometry, LevelInput};
use superreg_model::inference_device;

fn config() -> (BackboneConfig, PyramidConfig) {
    use BlockKind::*;
    // The paper's 3DMatch encoder at a small width.
    let b = BackboneConfig {
        architecture: vec![
            Simple,
            ResnetB,
            ResnetBStrided,
            ResnetB,
            ResnetB,
            ResnetBStrided,
            ResnetB,
            ResnetB,
        ],
        first_feats_dim: 16,
        num_kernel_points: 15,
    };
    let p = PyramidConfig {
        first_subsampling_dl: 0.1,
        auto_points: None,
        voxelize_input: false,
        num_levels: b.num_levels(),
        conv_radius: 2.5,
        neighborhood_limits: vec![20, 20, 20],
    };
    (b, p)
}

fn cloud(n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let f = i as f32;
            let (u, v) = ((f * 0.618_034).fract() * 3.0, (f * 0.414_214).fract() * 3.0);
            [u, v, 0.3 * (u * 2.0).sin() * v.cos()]
        })
        .collect()
}

fn features(points: &[[f32; 3]], shift: [f32; 3], b: &BackboneConfig, p: &PyramidConfig) -> (Vec<f32>, usize) {
    let device = inference_device();
    let pyr = build_pyramid(points, p).unwrap();
    let levels: Vec<LevelInput> = stack(&[&pyr])
        .iter()
        .enumerate()
        .map(|(l, s)| {
            let pts: Vec<[f32; 3]> = s
                .points
                .iter()
                .map(|q| [q[0] + shift[0], q[1] + shift[1], q[2] + shift[2]])
                .collect();
            let pools = s
                .pools
                .as_deref()
                .map(|v| (v, pyr.levels.get(l + 1).map_or(0, |x| x.points.len())));
            LevelInput::new(&pts, &s.neighbors, s.neighbor_limit, pools, s.lengths.clone(), &device)
        })
        .collect();
    let net = b.init(
        &KernelGeometry {
            first_subsampling_dl: 0.1,
            conv_radius: 2.5,
            kp_extent: 2.0,
        },
        &mut superreg_kernels::init::Seeder::new(3),
        &device,
    );
    let out: Tensor<2> = net.forward(&levels);
    let [n, c] = out.dims();
    assert_eq!(c, b.out_dim());
    (out.into_data().convert::<f32>().try_into_vec::<f32>().unwrap(), n)
}

#[test]
fn channel_plan_follows_the_kpconv_rule() {
    let (mut b, _) = config();
    b.first_feats_dim = 128;
    assert_eq!(b.num_levels(), 3);
    assert_eq!(b.out_dim(), 512);
    use BlockKind::*;
    b.architecture = vec![Simple, ResnetB, ResnetB, ResnetBStrided, ResnetB, ResnetB];
    b.first_feats_dim = 512;
    assert_eq!((b.num_levels(), b.out_dim()), (2, 1024));
}

#[test]
fn features_are_invariant_to_translation_and_input_order() {
    let (b, p) = config();
    let pts = cloud(1500);
    let (base, n) = features(&pts, [0.0; 3], &b, &p);
    assert!(n > 10 && base.iter().all(|v| v.is_finite()));
    assert!(base.iter().any(|v| *v != 0.0));
    let (moved, _) = features(&pts, [12.5, -3.0, 100.0], &b, &p);
    let max_diff = base
        .iter()
        .zip(&moved)
        .map(|(a, c)| (a - c).abs())
        .fold(0.0f32, f32::max);
    assert!(max_diff < 1e-3, "translation changed features by {max_diff}");
    // Reversed input: the superpoints (ordered by voxel) and their features are the same.
    let mut rev = pts.clone();
    rev.reverse();
    let (perm, n2) = features(&rev, [0.0; 3], &b, &p);
    assert_eq!(n, n2);
    let max_diff = base
        .iter()
        .zip(&perm)
        .map(|(a, c)| (a - c).abs())
        .fold(0.0f32, f32::max);
    assert!(max_diff < 1e-3, "input order changed features by {max_diff}");
}
