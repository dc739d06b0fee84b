//! The matchers and the registration head on synthetic superpoints with known answers.

use burn::tensor::{Device, Distribution, Tensor, TensorData};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_geometry::metrics::pose::{rotation_error_deg, translation_error};
use superreg_geometry::transform::Rigid;
use superreg_kernels::precision::Precision;
use superreg_model::filter::{Filter, FilterConfig};
use superreg_model::matching::{
    MatchWeight, MatcherConfig, MatcherKind, SinkhornParams, correlation, correspondences,
    global_softmax_correspondences, global_softmax_from_features, scores,
};
use superreg_model::{HeadConfig, inference_device, training_device};

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()
}

fn kinds() -> [MatcherKind; 3] {
    [
        MatcherKind::GlobalSoftmax,
        MatcherKind::DualSoftmax,
        MatcherKind::Sinkhorn,
    ]
}

fn corr(kind: MatcherKind, fx: &Tensor<3>, fy: &Tensor<3>, lx: &[usize], ly: &[usize], device: &Device) -> Vec<f32> {
    let cfg = MatcherConfig {
        kind,
        ..Default::default()
    };
    let p = SinkhornParams::new(device);
    values(correlation(
        fx.clone(),
        fy.clone(),
        lx,
        ly,
        &cfg,
        Some(&p),
        Precision::F32,
    ))
}

#[test]
fn matchers_normalise_respect_masks_and_permutations() {
    let device = inference_device();
    let (b, m, n, d) = (2, 7, 9, 16);
    let fx = Tensor::<3>::random([b, m, d], Distribution::Normal(0.0, 1.0), &device);
    let fy = Tensor::<3>::random([b, n, d], Distribution::Normal(0.0, 1.0), &device);
    let (lx, ly) = ([7, 5], [9, 6]);
    for kind in kinds() {
        let c = corr(kind, &fx, &fy, &lx, &ly, &device);
        let at = |bb: usize, i: usize, j: usize| c[(bb * m + i) * n + j];
        for bb in 0..b {
            for i in 0..m {
                let row: f32 = (0..n).map(|j| at(bb, i, j)).sum();
                for j in 0..n {
                    let v = at(bb, i, j);
                    assert!((0.0..=1.0 + 1e-6).contains(&v), "{kind:?}");
                    if i >= lx[bb] || j >= ly[bb] {
                        assert_eq!(v, 0.0, "{kind:?}: padding must be zero");
                    }
                }
                if i < lx[bb] {
                    match kind {
                        MatcherKind::GlobalSoftmax => assert!((row - 1.0).abs() < 1e-5, "{row}"),
                        _ => assert!(row <= 1.0 + 1e-5, "{kind:?}: {row}"),
                    }
                }
            }
        }
        // Padded features do not matter.
        let noise = Tensor::<3>::random([b, m, d], Distribution::Normal(0.0, 5.0), &device);
        let keep = superreg_model::matching::valid_mask(&lx, m, &device)
            .unsqueeze_dim::<3>(2)
            .expand([b, m, d]);
        let fx2 = fx.clone().mask_where(keep.bool_not(), noise);
        assert_eq!(corr(kind, &fx2, &fy, &lx, &ly, &device), c, "{kind:?}");
        // Permuting target superpoints permutes the columns.
        let perm: Vec<i64> = vec![8, 3, 1, 0, 7, 5, 2, 4, 6];
        let fy_first: Tensor<3> = fy.clone().slice([0..1, 0..n, 0..d]);
        let idx = Tensor::<1, burn::tensor::Int>::from_data(TensorData::new(perm.clone(), [n]), &device);
        let fy_perm = fy_first.clone().select(1, idx);
        let c1 = corr(
            kind,
            &fx.clone().slice([0..1, 0..m, 0..d]),
            &fy_first,
            &[7],
            &[9],
            &device,
        );
        let c2 = corr(
            kind,
            &fx.clone().slice([0..1, 0..m, 0..d]),
            &fy_perm,
            &[7],
            &[9],
            &device,
        );
        for i in 0..m {
            for (jn, &jo) in perm.iter().enumerate() {
                assert!((c2[i * n + jn] - c1[i * n + jo as usize]).abs() < 1e-5, "{kind:?}");
            }
        }
    }
}

#[test]
fn correspondences_are_anchored_on_the_smaller_cloud() {
    let device = inference_device();
    let fx = Tensor::<3>::random([2, 8, 4], Distribution::Normal(0.0, 1.0), &device);
    let fy = Tensor::<3>::random([2, 8, 4], Distribution::Normal(0.0, 1.0), &device);
    let (lx, ly) = ([5, 8], [8, 3]);
    let c = correlation(fx, fy, &lx, &ly, &MatcherConfig::default(), None, Precision::F32);
    let cs = correspondences(&c, &lx, &ly);
    let (src0, tgt0) = cs[0].host_indices();
    let (src1, tgt1) = cs[1].host_indices();
    assert_eq!(src0, vec![0, 1, 2, 3, 4]);
    assert!(tgt0.iter().all(|&j| j < 8));
    assert_eq!(tgt1, vec![0, 1, 2]);
    assert!(src1.iter().all(|&i| i < 8));
    // Each weight is the winning entry of C.
    let cv = values(c);
    let w = values(cs[0].weights.clone());
    for (i, &j) in tgt0.iter().enumerate() {
        let row = &cv[i * 8..i * 8 + 8];
        assert_eq!(w[i], row[j as usize]);
        assert!(row[..8].iter().all(|&v| v <= w[i]));
    }
}

/// At inference the global softmax's correspondences come from the scores without forming
/// `C` (`global_softmax_correspondences`): the same pairs and weights as the argmax of `C`,
/// for either anchor and with padding.
#[test]
fn correspondences_from_scores_equal_those_of_the_formed_correlation() {
    let device = inference_device();
    let fx = Tensor::<3>::random([2, 8, 4], Distribution::Normal(0.0, 2.0), &device);
    let fy = Tensor::<3>::random([2, 8, 4], Distribution::Normal(0.0, 2.0), &device);
    let (lx, ly) = ([5, 8], [8, 3]);
    let cfg = MatcherConfig::default();
    let formed = correspondences(
        &correlation(fx.clone(), fy.clone(), &lx, &ly, &cfg, None, Precision::F32),
        &lx,
        &ly,
    );
    let direct = global_softmax_correspondences(&scores(fx.clone(), fy.clone(), &cfg, Precision::F32), &lx, &ly);
    let fused = global_softmax_from_features(fx, fy, &cfg, Precision::F32, &lx, &ly);
    for ((a, b), c) in formed.iter().zip(&direct).zip(&fused) {
        assert_eq!(a.host_indices(), b.host_indices());
        assert_eq!(a.host_indices(), c.host_indices());
        let (wa, wb, wc) = (
            values(a.weights.clone()),
            values(b.weights.clone()),
            values(c.weights.clone()),
        );
        assert!(
            wa.iter().zip(&wb).all(|(x, y)| (x - y).abs() < 1e-6),
            "{wa:?} vs {wb:?}"
        );
        assert_eq!(wb, wc, "scores reduced as the product makes them");
    }
}

/// The same from the features on clouds of several GEMM row blocks each (130 and 70 rows:
/// 48-row f32 tasks, 32-row AMX ones), either anchor, each arithmetic the CPU has: the
/// reduction of the product's blocks as they come equals the scan of the stored scores.
#[test]
fn scores_reduced_block_by_block_equal_the_stored_scan() {
    let device = inference_device();
    for (m, n) in [(130, 70), (70, 130)] {
        let fx = Tensor::<3>::random([1, m, 48], Distribution::Normal(0.0, 1.0), &device);
        let fy = Tensor::<3>::random([1, n, 48], Distribution::Normal(0.0, 1.0), &device);
        let cfg = MatcherConfig::default();
        for p in [Precision::F32, Precision::Bf16] {
            if !p.supported_on(&device) {
                continue;
            }
            let stored = global_softmax_correspondences(&scores(fx.clone(), fy.clone(), &cfg, p), &[m], &[n]);
            let fused = global_softmax_from_features(fx.clone(), fy.clone(), &cfg, p, &[m], &[n]);
            assert_eq!(stored[0].host_indices(), fused[0].host_indices(), "{m}x{n} {p:?}");
            assert_eq!(
                values(stored[0].weights.clone()),
                values(fused[0].weights.clone()),
                "{m}x{n} {p:?}"
            );
        }
    }
}

/// 100 superpoints per cloud, target = pose(source), shuffled; 30 inliers whose features
/// match their true partner, 70 whose best match is a wrong superpoint with a weak score.
fn outlier_problem(device: &Device) -> (Tensor<3>, Tensor<3>, Tensor<3>, Tensor<3>, Rigid) {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (k, d) = (100, 32);
    let pose = Rigid::from_euler_xyz(0.4, -0.6, 1.2).compose(&Rigid::from_translation([0.5, -0.2, 0.3]));
    let src: Vec<[f32; 3]> = (0..k)
        .map(|_| {
            [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ]
        })
        .collect();
    let mut perm: Vec<usize> = (0..k).collect();
    perm.shuffle(&mut rng);
    let mut tgt = vec![[0.0f32; 3]; k];
    for i in 0..k {
        tgt[perm[i]] = pose.apply_f32(&src[i]);
    }
    let unit = |rng: &mut ChaCha8Rng, norm: f32| {
        let v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let l = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.into_iter().map(|x| x * norm / l).collect::<Vec<f32>>()
    };
    let mut fx = vec![vec![0.0f32; d]; k];
    let mut fy = vec![vec![0.0f32; d]; k];
    for i in 0..k {
        fy[perm[i]] = unit(&mut rng, 6.0);
    }
    for i in 0..k {
        if i < 30 {
            fx[i] = fy[perm[i]].clone();
        } else {
            // Weakly similar to a wrong target.
            let wrong = perm[(i + 17) % k];
            let noise = unit(&mut rng, 6.0);
            fx[i] = (0..d).map(|c| 0.3 * fy[wrong][c] + noise[c]).collect();
        }
    }
    let t3 = |v: Vec<f32>, dd: usize| Tensor::<3>::from_data(TensorData::new(v, [1, k, dd]), device);
    (
        t3(fx.concat(), d),
        t3(fy.concat(), d),
        t3(src.concat(), 3),
        t3(tgt.concat(), 3),
        pose,
    )
}

/// The paper's matcher with these filters.
fn filtered(filters: FilterConfig) -> HeadConfig {
    HeadConfig {
        filters,
        ..Default::default()
    }
}

/// Overlap probabilities of one for every superpoint of a pair of 100 each.
fn full_overlap(device: &Device) -> Tensor<2> {
    Tensor::ones([1, 100], device)
}

fn estimate(cfg: HeadConfig, device: &Device) -> (Rigid, superreg_model::HeadOutput) {
    let o = full_overlap(device);
    estimate_with(cfg, [&o, &o], device)
}

fn estimate_with(cfg: HeadConfig, overlap: [&Tensor<2>; 2], device: &Device) -> (Rigid, superreg_model::HeadOutput) {
    let (fx, fy, px, py, _) = outlier_problem(device);
    let head = cfg.init(3, device);
    let out = head.forward(fx, fy, &px, &py, [&[100], &[100]], overlap, false);
    let r = values(out.rotation.clone());
    let t = values(out.translation.clone());
    let rows = [
        [r[0], r[1], r[2], t[0]],
        [r[3], r[4], r[5], t[1]],
        [r[6], r[7], r[8], t[2]],
        [0.0, 0.0, 0.0, 1.0],
    ];
    (Rigid::from_rows4(&rows.map(|row| row.map(f64::from))), out)
}

#[test]
fn head_recovers_the_pose_through_70_percent_outliers() {
    let device = inference_device();
    let (.., truth) = outlier_problem(&device);
    // All correspondences, weighted: outliers carry little weight, the pose is close.
    let (est, out) = estimate(
        filtered(FilterConfig {
            filter: Filter::None,
            ..Default::default()
        }),
        &device,
    );
    assert_eq!(out.pairs[0].kept.len(), 100);
    let (rre, rte) = (rotation_error_deg(&est, &truth), translation_error(&est, &truth));
    assert!(rre < 15.0 && rte < 0.3, "no filter: {rre} deg, {rte}");
    // Top 15 %: only inliers remain, and the solve is exact.
    let (est, out) = estimate(HeadConfig::default(), &device);
    assert_eq!(out.pairs[0].kept.len(), 15);
    assert!(
        rotation_error_deg(&est, &truth) < 0.01 && translation_error(&est, &truth) < 1e-4,
        "{est:?}"
    );
    // RANSAC on all correspondences finds the inliers too.
    let ransac = FilterConfig {
        filter: Filter::Ransac,
        ransac_iterations: 500,
        ransac_threshold: 0.05,
        ..Default::default()
    };
    let (est, _) = estimate(filtered(ransac), &device);
    assert!(rotation_error_deg(&est, &truth) < 0.01 && translation_error(&est, &truth) < 1e-4);
}

/// With `weight = "correlation_and_overlap"` each weight is `C(x_i, y_i)` times both ends'
/// overlap probabilities, exactly; where the overlap head tells the 70 outlier sources apart,
/// the weighted Kabsch over every correspondence becomes exact, where the correlation alone
/// leaves it degrees off.
#[test]
fn overlap_probabilities_weigh_the_matches() {
    let device = inference_device();
    let (.., truth) = outlier_problem(&device);
    let all = FilterConfig {
        filter: Filter::None,
        ..Default::default()
    };
    let weighted = |weight| HeadConfig {
        matcher: MatcherConfig {
            weight,
            ..Default::default()
        },
        filters: all,
    };
    let (plain, out) = estimate(weighted(MatchWeight::Correlation), &device);
    let (c_src, c_tgt) = out.pairs[0].all.host_indices();
    let c = values(out.pairs[0].all.weights.clone());
    // The first 30 sources are the inliers; the targets keep a probability of 0.8.
    let ox: Vec<f32> = (0..100).map(|i| if i < 30 { 0.9 } else { 0.01 }).collect();
    let ox = Tensor::<2>::from_data(TensorData::new(ox.clone(), [1, 100]), &device);
    let oy = full_overlap(&device).mul_scalar(0.8);
    let (est, out) = estimate_with(weighted(MatchWeight::CorrelationAndOverlap), [&ox, &oy], &device);
    let (src, tgt) = out.pairs[0].all.host_indices();
    assert_eq!((&src, &tgt), (&c_src, &c_tgt), "the same correspondences");
    let w = values(out.pairs[0].all.weights.clone());
    for (k, (&i, (&wk, &ck))) in src.iter().zip(w.iter().zip(&c)).enumerate() {
        let want = ck * if i < 30 { 0.9 } else { 0.01 } * 0.8;
        assert!(
            (wk - want).abs() <= 1e-6 * want.abs().max(1e-6),
            "{k}: {wk} against {want}"
        );
    }
    let plain_rre = rotation_error_deg(&plain, &truth);
    let rre = rotation_error_deg(&est, &truth);
    assert!(plain_rre > 0.5, "the correlation alone: {plain_rre} deg");
    assert!(
        rre < 0.1 * plain_rre,
        "with the overlap: {rre} deg against {plain_rre} deg"
    );
}

/// Training and inference filter separately: the autodiff device takes `train_filter`.
#[test]
fn training_and_inference_have_their_own_filter() {
    let cfg = filtered(FilterConfig {
        filter: Filter::None,
        ..Default::default()
    });
    for (device, kept) in [(inference_device(), 100), (training_device(), 15)] {
        let (fx, fy, px, py, _) = outlier_problem(&device);
        let o = full_overlap(&device);
        let out = cfg
            .init(0, &device)
            .forward(fx, fy, &px, &py, [&[100], &[100]], [&o, &o], false);
        assert_eq!(out.pairs[0].kept.len(), kept, "autodiff: {}", device.is_autodiff());
    }
}

/// Training and inference normalise separately: the autodiff device takes `train_kind` (here
/// the global softmax, whose kept weights are its row maxima), inference `kind` (the dual
/// softmax, whose weights are smaller: a product of two softmaxes). Sinkhorn's learned
/// parameters tie both to it alike.
#[test]
fn training_and_inference_have_their_own_matcher() {
    let matcher = |kind, train_kind| HeadConfig {
        matcher: MatcherConfig {
            kind,
            train_kind,
            ..Default::default()
        },
        ..Default::default()
    };
    let split = matcher(MatcherKind::DualSoftmax, Some(MatcherKind::GlobalSoftmax));
    let weights = |cfg: &HeadConfig, device: &Device| {
        let (fx, fy, px, py, _) = outlier_problem(device);
        let o = full_overlap(device);
        let out = cfg
            .init(0, device)
            .forward(fx, fy, &px, &py, [&[100], &[100]], [&o, &o], false);
        let mut w = values(out.pairs[0].all.weights.clone());
        w.sort_by(f32::total_cmp);
        w
    };
    for device in [inference_device(), training_device()] {
        let kind = if device.is_autodiff() {
            MatcherKind::GlobalSoftmax
        } else {
            MatcherKind::DualSoftmax
        };
        let (got, want) = (weights(&split, &device), weights(&matcher(kind, None), &device));
        assert!(
            got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5),
            "autodiff: {}",
            device.is_autodiff()
        );
    }
    let e = matcher(MatcherKind::Sinkhorn, Some(MatcherKind::GlobalSoftmax))
        .matcher
        .validate()
        .unwrap_err();
    assert!(e.contains("matcher.train_kind"), "{e}");
}

#[test]
fn the_pose_is_differentiable_in_the_features() {
    let device = training_device();
    let (fx, fy, px, py, _) = outlier_problem(&device);
    let fx = fx.require_grad();
    for kind in kinds() {
        let head = HeadConfig {
            matcher: MatcherConfig {
                kind,
                ..Default::default()
            },
            ..Default::default()
        }
        .init(0, &device);
        let o = full_overlap(&device);
        let out = head.forward(fx.clone(), fy.clone(), &px, &py, [&[100], &[100]], [&o, &o], false);
        let grads = (out.rotation.sum() + out.translation.sum()).backward();
        let g = values(fx.grad(&grads).unwrap());
        assert!(
            g.iter().all(|v| v.is_finite()) && g.iter().any(|v| *v != 0.0),
            "{kind:?}"
        );
        if let Some(p) = &head.sinkhorn {
            assert!(p.alpha.val().grad(&grads).is_some(), "alpha receives a gradient");
        }
    }
}
