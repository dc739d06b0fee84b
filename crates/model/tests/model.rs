//! The whole network on small real-structured pairs: shapes and padding of a batch, and a
//! non-zero gradient of the total loss for every trainable parameter; where wgpu is built,
//! its forward pass and every parameter's gradient against ndarray's.

mod common;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use common::{configs, loss_of, to_batch, two_pairs};
use superreg_model::training_device;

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
    let (pyr, poses) = two_pairs(&pcfg);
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
    let l = loss_of(&model, &out, &poses);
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

/// The untrained network's output on the two test pairs (inference device), with their poses.
fn untrained_forward() -> (
    superreg_model::output::ModelOutput,
    Vec<superreg_geometry::transform::Rigid>,
) {
    let device = superreg_model::inference_device();
    let (cfg, pcfg) = configs();
    let (pyr, poses) = two_pairs(&pcfg);
    let out = cfg
        .init(&device)
        .forward(&to_batch(&pyr.iter().collect::<Vec<_>>(), 2, &device));
    (out, poses)
}

/// The transformation loss is the paper's: per pair the L1 norm of `T_gt x_i - T_pred x_i`
/// (summed over x, y, z) averaged over the source superpoints, summed over the pairs; the
/// released code's reduction (a mean over the coordinates too) is a third of it.
#[test]
fn the_transformation_loss_is_the_papers_l1_norm() {
    use superreg_model::loss::{TransformL1, transform_loss};
    let (out, poses) = untrained_forward();
    let est = out.head.host_poses();
    let want: f64 = (0..2)
        .map(|b| {
            let pts = out.src.host_points(b);
            let l1: f64 = pts
                .iter()
                .map(|p| {
                    let (g, e) = (poses[b].apply_f32(p), est[b].apply_f32(p));
                    (0..3).map(|k| (g[k] as f64 - e[k] as f64).abs()).sum::<f64>()
                })
                .sum();
            l1 / pts.len() as f64
        })
        .sum();
    let value = |r| superreg_kernels::host::floats(transform_loss(&out, &poses, r))[0] as f64;
    let (paper, release) = (value(TransformL1::Paper), value(TransformL1::Release));
    assert!((paper - want).abs() < 1e-4 * want, "{paper} against {want}");
    assert!(
        (3.0 * release - paper).abs() < 1e-5 * paper,
        "{release} x 3 against {paper}"
    );
}

/// InfoNCE on the matcher's own similarity (`loss.feature_logits = "matcher"`) is, anchor by
/// anchor, `-log` of the global softmax's row at the partner over the targets not excluded:
/// checked against an f64 computation from the features, with radii that exclude nothing but
/// the partner's neighbours beyond reach. Both ways (`loss.feature_directions = "both"`), it
/// is the mean of that and the same from the target's anchors to the source's superpoints
/// under the inverse pose.
#[test]
fn infonce_on_the_matcher_scores_is_the_softmax_cross_entropy_at_the_partner() {
    use superreg_geometry::neighbors::KdIndex;
    use superreg_model::loss::{FeatureDirections, Radii, Similarity, feature_loss};
    let (out, poses) = untrained_forward();
    let radii = Radii {
        positive: 0.3,
        negative: 1e-6,
    };
    let d = out.src.feats.dims()[2];
    let scale = 1.0 / (d as f64).sqrt();
    let feats = |f: &Tensor<3>, b: usize, n: usize| -> Vec<Vec<f64>> {
        let v = superreg_kernels::host::floats(f.clone().slice([b..b + 1, 0..n, 0..d]).flatten::<1>(0, 2));
        v.chunks(d).map(|r| r.iter().map(|&x| x as f64).collect()).collect()
    };
    // Mean over anchors of -log softmax at the partner, anchors `fa` at `moved`.
    let one_way = |fa: &[Vec<f64>], moved: &[[f32; 3]], fc: &[Vec<f64>], at: &[[f32; 3]]| {
        let index = KdIndex::new(at);
        let mut terms = Vec::new();
        for (i, p) in moved.iter().enumerate() {
            let Some((j, d2)) = index.nearest_one(p) else {
                continue;
            };
            if (d2 as f64) >= radii.positive.powi(2) {
                continue;
            }
            let s: Vec<f64> = fc
                .iter()
                .map(|t| scale * fa[i].iter().zip(t).map(|(a, b)| a * b).sum::<f64>())
                .collect();
            let top = s.iter().cloned().fold(f64::MIN, f64::max);
            let lse = top + s.iter().map(|v| (v - top).exp()).sum::<f64>().ln();
            terms.push(lse - s[j as usize]);
        }
        assert!(!terms.is_empty(), "a pair has anchors both ways");
        terms.iter().sum::<f64>() / terms.len() as f64
    };
    let (mut forward, mut both) = (Vec::new(), Vec::new());
    for (b, pose) in poses.iter().enumerate() {
        let (m, n) = (out.src.lengths[b], out.tgt.lengths[b]);
        let (fs, ft) = (feats(&out.src.feats, b, m), feats(&out.tgt.feats, b, n));
        let (src, tgt) = (out.src.host_points(b), out.tgt.host_points(b));
        let moved: Vec<[f32; 3]> = src.iter().map(|p| pose.apply_f32(p)).collect();
        let back: Vec<[f32; 3]> = tgt.iter().map(|p| pose.inverse().apply_f32(p)).collect();
        let there = one_way(&fs, &moved, &ft, &tgt);
        forward.push(there);
        both.push(0.5 * (there + one_way(&ft, &back, &fs, &src)));
    }
    for (directions, per_pair) in [
        (FeatureDirections::SourceToTarget, forward),
        (FeatureDirections::Both, both),
    ] {
        let want = per_pair.iter().sum::<f64>() / per_pair.len() as f64;
        let got = feature_loss(Similarity::Scaled(scale), &out, &poses, radii, directions);
        let got = superreg_kernels::host::floats(got)[0] as f64;
        assert!(
            (got - want).abs() < 1e-4 * want.abs().max(1.0),
            "{directions:?}: {got} against {want}"
        );
    }
}

/// The fused inference paths (no autodiff: one-op instance norms, KPConv with its influences
/// inside and its product fed block by block, the max pool without winners, LayerNorm in one
/// pass, the GEMM epilogues) against the training device's ops with a backward on the same
/// seeded model and batch: the same features and the same superpoints.
#[cfg(feature = "ndarray")]
#[test]
fn inference_paths_match_the_training_paths() {
    use superreg_kernels::host::floats;
    let (cfg, pcfg) = configs();
    let (pyr, _) = two_pairs(&pcfg);
    let pairs = [&pyr[0], &pyr[2]];
    let run = |device: &burn::tensor::Device| {
        let out = cfg.init(device).forward(&to_batch(&pairs, 1, device));
        [floats(out.src.feats), floats(out.tgt.feats)]
    };
    let (inference, training) = (run(&superreg_model::inference_device()), run(&training_device()));
    for (what, (a, b)) in ["source", "target"].iter().zip(inference.iter().zip(&training)) {
        assert_eq!(a.len(), b.len());
        assert!(a.iter().any(|&v| v != 0.0), "{what} features are all zero");
        let d = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        // LayerNorm outputs (unit scale): f32 sums in another order only.
        assert!(d < 1e-4, "{what} features differ by {d}");
    }
}

/// A forward pass in two stages, each cloud's features computed on its own and one target's
/// shared by two sources (`features`, `CloudFeatures::select`, `match_features`), gives what
/// the batched forward of the same two pairs gives: the backbone reads each cloud alone.
#[test]
fn features_of_each_cloud_once_give_the_batched_forward() {
    use superreg_kernels::host::floats;
    let (cfg, pcfg) = configs();
    let (pyr, _) = two_pairs(&pcfg);
    let device = superreg_model::inference_device();
    let model = cfg.init(&device);
    // Both sources against the first target, batched as two pairs.
    let batched = model.forward(&to_batch(&[&pyr[0], &pyr[1], &pyr[2], &pyr[2]], 2, &device));
    let sources = model.features(&to_batch(&[&pyr[0], &pyr[1]], 1, &device).levels);
    let target = model.features(&to_batch(&[&pyr[2]], 1, &device).levels);
    let staged = model.match_features(&sources, &target.select(&[0, 0]), None);
    for (what, a, b) in [
        ("source features", floats(batched.src.feats), floats(staged.src.feats)),
        ("target features", floats(batched.tgt.feats), floats(staged.tgt.feats)),
        ("rotations", floats(batched.head.rotation), floats(staged.head.rotation)),
    ] {
        assert_eq!(a.len(), b.len(), "{what}");
        let d = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(d < 1e-5, "{what} differ by {d}");
    }
    assert_eq!(batched.src.host, staged.src.host);
    assert_eq!(batched.tgt.host, staged.tgt.host);
}

/// The lavapipe (wgpu) side of the comparisons; `inference_device()` may be CUDA when that
/// feature is built too.
#[cfg(all(feature = "ndarray", feature = "wgpu"))]
fn wgpu() -> burn::tensor::Device {
    burn::tensor::Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)
}

#[cfg(all(feature = "ndarray", feature = "wgpu"))]
fn worst(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max)
}

/// The same seeded model and batch on wgpu and on ndarray give the same forward pass. Runs
/// where both backends are built (`--features wgpu`; CI uses a software Vulkan driver).
#[cfg(all(feature = "ndarray", feature = "wgpu"))]
#[test]
#[allow(deprecated)] // burn-ndarray is deprecated upstream; it is the reference here
fn wgpu_forward_matches_ndarray() {
    use superreg_kernels::host::floats;
    let (cfg, pcfg) = configs();
    let (pyr, _) = two_pairs(&pcfg);
    let pairs = [&pyr[0], &pyr[2]];
    let run = |device: &burn::tensor::Device| {
        let out = cfg.init(device).forward(&to_batch(&pairs, 1, device));
        [
            floats(out.src.feats),
            floats(out.tgt.feats),
            floats(out.head.rotation),
            floats(out.head.translation),
        ]
    };
    let gpu = run(&wgpu());
    let cpu = run(&burn::tensor::Device::ndarray());
    assert!(gpu[0].iter().any(|&v| v != 0.0), "the wgpu features are all zero");
    let names = ["source features", "target features", "rotations", "translations"];
    let diffs: Vec<(&str, f32)> = names
        .iter()
        .zip(gpu.iter().zip(&cpu))
        .map(|(n, (g, c))| (*n, worst(g, c)))
        .collect();
    eprintln!("wgpu vs ndarray, largest differences: {diffs:?}");
    // Features are LayerNorm outputs (unit scale): f32 reduction order differs only.
    for (what, d) in diffs {
        assert!(d < 1e-4, "{what} differ by {d}");
    }
}

/// Every parameter's gradient of the total loss, in visiting order, as host values.
#[cfg(all(feature = "ndarray", feature = "wgpu"))]
struct AllGrads<'a> {
    grads: &'a burn::tensor::Gradients,
    out: Vec<(String, Vec<f32>)>,
}

#[cfg(all(feature = "ndarray", feature = "wgpu"))]
impl ModuleVisitor for AllGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = param.val().grad(self.grads) {
            let name = format!("#{} {:?}", self.out.len(), param.val().dims());
            self.out.push((name, superreg_kernels::host::floats(g)));
        }
    }
}

/// One training step's gradients on wgpu equal ndarray's (fused host kernels against the
/// composed device path) for every parameter, on two pairs with padding: within 2e-3 of the
/// parameter's largest gradient (f32 sums in another order, through the whole network: the
/// instance norms' means alone move one gradient of this model by 1.2e-3, on ndarray too,
/// where summing the points in reverse order gives the same figure against the forward order), that
/// scale floored at 1e-4 of the model's largest gradient (biases in front of a normalisation
/// have a gradient of zero in exact arithmetic: f32 noise, ~1e-9, is all there is to compare).
#[cfg(all(feature = "ndarray", feature = "wgpu"))]
#[test]
#[allow(deprecated)] // burn-ndarray is deprecated upstream; it is the reference here
fn wgpu_gradients_match_ndarray() {
    let (cfg, pcfg) = configs();
    let (pyr, poses) = two_pairs(&pcfg);
    let run = |device: burn::tensor::Device| {
        let device = device.autodiff();
        let model = cfg.init(&device);
        let out = model.forward(&to_batch(&pyr.iter().collect::<Vec<_>>(), 2, &device));
        let l = loss_of(&model, &out, &poses);
        let total = l.total.clone().into_scalar::<f32>();
        let grads = l.total.backward();
        let mut v = AllGrads {
            grads: &grads,
            out: Vec::new(),
        };
        model.visit(&mut v);
        (total, v.out)
    };
    let (gpu_loss, gpu) = run(wgpu());
    let (cpu_loss, cpu) = run(burn::tensor::Device::ndarray());
    assert!(
        (gpu_loss - cpu_loss).abs() < 1e-4 * cpu_loss.abs().max(1.0),
        "loss {gpu_loss} vs {cpu_loss}"
    );
    assert_eq!(gpu.len(), cpu.len(), "parameters with a gradient");
    assert!(cpu.len() > 20, "{} gradients compared", cpu.len());
    let largest = |v: &[f32]| v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    let floor = 1e-4 * cpu.iter().map(|(_, c)| largest(c)).fold(0.0f32, f32::max);
    assert!(floor > 0.0, "all gradients are zero");
    let mut worst_rel = 0.0f32;
    for ((name, g), (_, c)) in gpu.iter().zip(&cpu) {
        let scale = largest(c).max(floor);
        let rel = worst(g, c) / scale;
        worst_rel = worst_rel.max(rel);
        assert!(
            rel < 2e-3,
            "parameter {name}: gradients differ by {rel} of their scale {scale}"
        );
    }
    eprintln!(
        "wgpu vs ndarray: {} gradients, largest relative difference {worst_rel:e}",
        cpu.len()
    );
}

/// The seeded model's forward pass on the first pair of [`two_pairs`] with the matmuls in
/// `precision`: source and target features and the rotation, on the host.
#[cfg(feature = "ndarray")]
fn forward_in(
    cfg: &superreg_model::ModelConfig,
    pcfg: &superreg_data::pyramid::PyramidConfig,
    precision: superreg_kernels::precision::Precision,
    device: &burn::tensor::Device,
) -> [Vec<f32>; 3] {
    use superreg_kernels::host::floats;
    let (pyr, _) = two_pairs(pcfg);
    let pairs = [&pyr[0], &pyr[2]];
    let model = superreg_model::ModelConfig {
        precision,
        ..cfg.clone()
    }
    .init(device);
    let out = model.forward(&to_batch(&pairs, 1, device));
    [floats(out.src.feats), floats(out.tgt.feats), floats(out.head.rotation)]
}

/// Half precision on wgpu (where the adapter has f16): the same seeded model's forward pass
/// with the backbone's and the transformer's matmuls in f16 stays close to f32 (the bound is
/// f16's own: ~1e-3 relative per product, through the whole network), and a training step's
/// loss and gradients reach the f32 parameters, finite and close to f32's.
#[cfg(all(feature = "ndarray", feature = "wgpu"))]
#[test]
fn wgpu_half_precision_forward_is_close_to_f32() {
    use superreg_kernels::host::floats;
    use superreg_kernels::precision::Precision;
    let device = wgpu();
    if !Precision::F16.supported_on(&device) {
        eprintln!("this wgpu adapter has no f16 arithmetic: nothing to compare");
        assert!(std::env::var("CI").is_err(), "CI's lavapipe is expected to have f16");
        return;
    }
    let (cfg, pcfg) = configs();
    let run = |precision| forward_in(&cfg, &pcfg, precision, &device);
    let (full, half) = (run(Precision::F32), run(Precision::F16));
    let d: Vec<f32> = full.iter().zip(&half).map(|(a, b)| worst(a, b)).collect();
    eprintln!(
        "f16 against f32 on wgpu: features {} / {}, rotation {}",
        d[0], d[1], d[2]
    );
    assert!(d[0] < 0.05 && d[1] < 0.05, "features differ by {} / {}", d[0], d[1]);
    assert!(d[2] < 0.02, "rotations differ by {}", d[2]);

    let (pyr, poses) = two_pairs(&pcfg);
    let train = |precision: Precision| {
        let device = device.clone().autodiff();
        let model = superreg_model::ModelConfig {
            precision,
            ..cfg.clone()
        }
        .init(&device);
        let out = model.forward(&to_batch(&pyr.iter().collect::<Vec<_>>(), 2, &device));
        let l = loss_of(&model, &out, &poses);
        let total = l.total.clone().into_scalar::<f32>();
        let grads = l.total.backward();
        let g = model
            .feat_proj
            .weight
            .val()
            .grad(&grads)
            .expect("a gradient for the projection");
        (total, floats(g))
    };
    let ((l32, g32), (l16, g16)) = (train(Precision::F32), train(Precision::F16));
    let scale = g32.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    eprintln!(
        "f16 training step: loss {l16} (f32 {l32}), projection gradient within {} of its scale {scale}",
        worst(&g16, &g32) / scale
    );
    assert!(g16.iter().all(|v| v.is_finite()));
    assert!((l16 - l32).abs() < 0.02 * l32.abs(), "loss {l16} against {l32}");
    assert!(
        worst(&g16, &g32) < 0.1 * scale,
        "projection gradients differ by {}",
        worst(&g16, &g32)
    );
}

/// bf16 on the host kernels (AMX where the CPU has it, else AVX-512 BF16): the same seeded
/// model's forward pass stays close to f32. Heads are 32 wide so that the attention's products
/// run in bf16 too. bf16 keeps 8 significant bits (~4e-3 relative per product, 8x f16's), so
/// the bound is on the mean: features within 2 % of their mean magnitude on average, rotation
/// entries within 3e-2.
#[cfg(feature = "ndarray")]
#[test]
fn host_bf16_forward_is_close_to_f32() {
    use superreg_kernels::precision::Precision;
    let device = superreg_model::inference_device();
    if !Precision::Bf16.supported_on(&device) {
        eprintln!("no bf16 arithmetic on this CPU: nothing to compare");
        return;
    }
    let (cfg, pcfg) = configs();
    let cfg = superreg_model::ModelConfig {
        transformer: superreg_model::transformer::TransformerConfig {
            d_model: 64,
            heads: 2,
            ..cfg.transformer
        },
        ..cfg
    };
    let run = |precision| forward_in(&cfg, &pcfg, precision, &device);
    let (full, half) = (run(Precision::F32), run(Precision::Bf16));
    // Mean absolute difference over the mean magnitude, and the largest difference.
    let mean = |v: &[f32]| v.iter().map(|x| x.abs()).sum::<f32>() / v.len() as f32;
    let rel = |a: &[f32], b: &[f32]| {
        let diff: Vec<f32> = a.iter().zip(b).map(|(x, y)| x - y).collect();
        mean(&diff) / mean(a)
    };
    let worst = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    let (rs, rt) = (rel(&full[0], &half[0]), rel(&full[1], &half[1]));
    let (ws, wt, wr) = (
        worst(&full[0], &half[0]),
        worst(&full[1], &half[1]),
        worst(&full[2], &half[2]),
    );
    eprintln!(
        "bf16 against f32 on the host: features {rs:.2e} / {rt:.2e} relative (largest {ws} / {wt}), rotation {wr}"
    );
    assert!(ws > 0.0, "bf16 gave f32's features exactly: it did not run");
    assert!(
        rs < 0.02 && rt < 0.02,
        "features differ by {rs} / {rt} of their mean magnitude"
    );
    assert!(wr < 0.03, "rotations differ by {wr}");
}

/// `model.position_encoding = "none"`: the transformer sees the backbone's features alone, so
/// where the superpoints of a pair sit does not change its enhanced features (the backbone's
/// features kept, every superpoint moved by the same vector); with the paper's sine encoding
/// of the coordinates it does.
#[test]
fn without_the_position_encoding_features_ignore_where_the_pair_sits() {
    use superreg_kernels::host::floats;
    use superreg_model::transformer::PositionEncoding;
    let (cfg, pcfg) = configs();
    let (pyr, _) = two_pairs(&pcfg);
    let device = superreg_model::inference_device();
    let moved = |c: &superreg_model::model::CloudFeatures| superreg_model::model::CloudFeatures {
        points: c
            .points
            .iter()
            .map(|cloud| cloud.iter().map(|p| [p[0] + 0.37, p[1] - 1.5, p[2] + 0.8]).collect())
            .collect(),
        ..c.clone()
    };
    let change = |encoding| {
        let mut c = cfg.clone();
        c.transformer.position_encoding = encoding;
        let model = c.init(&device);
        let src = model.features(&to_batch(&[&pyr[0]], 1, &device).levels);
        let tgt = model.features(&to_batch(&[&pyr[2]], 1, &device).levels);
        let (here, there) = (
            model.match_features(&src, &tgt, None),
            model.match_features(&moved(&src), &moved(&tgt), None),
        );
        [(here.src.feats, there.src.feats), (here.tgt.feats, there.tgt.feats)]
            .into_iter()
            .flat_map(|(a, b)| {
                let (a, b) = (floats(a), floats(b));
                a.iter().zip(&b).map(|(x, y)| (x - y).abs()).collect::<Vec<_>>()
            })
            .fold(0.0f32, f32::max)
    };
    let none = change(PositionEncoding::None);
    assert_eq!(none, 0.0, "without the encoding the features move by {none}");
    let sine = change(PositionEncoding::Sine);
    assert!(sine > 0.1, "with the sine encoding the features move by {sine}");
}
