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
        frames: Default::default(),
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

/// The backbone's features of `points`' pyramid with every level's points moved by `motion`
/// (the neighbourhoods kept: the grids of a turned cloud would fall elsewhere).
fn moved_features(
    points: &[[f32; 3]],
    motion: impl Fn([f32; 3]) -> [f32; 3],
    b: &BackboneConfig,
    p: &PyramidConfig,
) -> (Vec<f32>, usize) {
    let device = inference_device();
    let pyr = build_pyramid(points, p).unwrap();
    let levels: Vec<LevelInput> = stack(&[&pyr])
        .iter()
        .enumerate()
        .map(|(l, s)| {
            let pts: Vec<[f32; 3]> = s.points.iter().map(|&q| motion(q)).collect();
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

fn features(points: &[[f32; 3]], shift: [f32; 3], b: &BackboneConfig, p: &PyramidConfig) -> (Vec<f32>, usize) {
    moved_features(points, |q| [q[0] + shift[0], q[1] + shift[1], q[2] + shift[2]], b, p)
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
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

/// With local frames a turned cloud gives the same features; in the cloud's axes it does not.
#[test]
fn local_frames_make_the_features_invariant_to_a_turn() {
    use superreg_model::backbone::Frames;
    let (mut b, p) = config();
    let pts = cloud(1500);
    // 100 deg about an oblique axis, then a shift.
    let axis = nalgebra::Unit::new_normalize(nalgebra::Vector3::new(0.3, -0.5, 0.8));
    let r = nalgebra::Rotation3::from_axis_angle(&axis, 100f64.to_radians());
    let turn = |q: [f32; 3]| {
        let v = r * nalgebra::Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
        [v[0] as f32 + 4.0, v[1] as f32, v[2] as f32 - 2.0]
    };
    let scale = |f: &[f32]| f.iter().map(|v| v.abs()).fold(0.0, f32::max);
    let (base, _) = moved_features(&pts, |q| q, &b, &p);
    let (turned, _) = moved_features(&pts, turn, &b, &p);
    let global = max_diff(&base, &turned);
    assert!(global > 0.05 * scale(&base), "the cloud's axes: off by only {global}");
    b.frames = Frames::Local;
    let (base, _) = moved_features(&pts, |q| q, &b, &p);
    let (turned, _) = moved_features(&pts, turn, &b, &p);
    let local = max_diff(&base, &turned);
    assert!(base.iter().any(|v| *v != 0.0));
    assert!(local < 1e-3 * scale(&base).max(1.0), "local frames: off by {local}");
}
