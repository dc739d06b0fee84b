//! The differentiable weighted Kabsch against the f64 reference solver and against central
//! finite differences (in f64 on the default backend).

use burn::tensor::{DType, Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_geometry::kabsch::weighted_kabsch as reference;
use superreg_geometry::transform::Rigid;
use superreg_model::{inference_device, training_device, weighted_kabsch};

fn tensor<const D: usize>(values: &[f64], shape: [usize; D], device: &Device, dtype: DType) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values.to_vec(), shape), (device, dtype))
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data().convert::<f64>().try_into_vec::<f64>().unwrap()
}

/// Source points, target points, weights and the pose that maps one onto the other.
type Problem = (Vec<[f64; 3]>, Vec<[f64; 3]>, Vec<f64>, Rigid);

/// Random source points, target = pose(source) + noise, and positive weights.
fn problem(rng: &mut ChaCha8Rng, k: usize, noise: f64, planar: bool) -> Problem {
    let pose = Rigid::from_euler_xyz(
        rng.random_range(-3.0..3.0),
        rng.random_range(-1.5..1.5),
        rng.random_range(-3.0..3.0),
    )
    .compose(&Rigid::from_translation([
        rng.random_range(-2.0..2.0),
        rng.random_range(-2.0..2.0),
        rng.random_range(-2.0..2.0),
    ]));
    let src: Vec<[f64; 3]> = (0..k)
        .map(|_| {
            [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                if planar { 0.0 } else { rng.random_range(-1.0..1.0) },
            ]
        })
        .collect();
    let tgt = src
        .iter()
        .map(|p| {
            let q = pose.apply(&nalgebra::Vector3::from(*p));
            [
                q.x + noise * rng.random_range(-1.0..1.0),
                q.y + noise * rng.random_range(-1.0..1.0),
                q.z + noise * rng.random_range(-1.0..1.0),
            ]
        })
        .collect();
    let w = (0..k).map(|_| rng.random_range(0.05..1.0)).collect();
    (src, tgt, w, pose)
}

fn flat(p: &[[f64; 3]]) -> Vec<f64> {
    p.iter().flatten().copied().collect()
}

#[test]
fn forward_equals_the_f64_reference_solver() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let device = inference_device();
    let (b, k) = (4, 40);
    let problems: Vec<_> = (0..b).map(|i| problem(&mut rng, k, 0.05, i == 3)).collect();
    let src: Vec<f64> = problems.iter().flat_map(|p| flat(&p.0)).collect();
    let tgt: Vec<f64> = problems.iter().flat_map(|p| flat(&p.1)).collect();
    let w: Vec<f64> = problems.iter().flat_map(|p| p.2.clone()).collect();
    let (r, t) = weighted_kabsch(
        tensor(&src, [b, k, 3], &device, DType::F32),
        tensor(&tgt, [b, k, 3], &device, DType::F32),
        tensor(&w, [b, k], &device, DType::F32),
    );
    assert_eq!(r.dims(), [b, 3, 3]);
    assert_eq!(t.dims(), [b, 3]);
    let (r, t) = (values(r), values(t));
    for (i, p) in problems.iter().enumerate() {
        let want = reference(&p.0, &p.1, &p.2).unwrap();
        for row in 0..3 {
            for col in 0..3 {
                assert!(
                    (r[i * 9 + row * 3 + col] - want.rotation[(row, col)]).abs() < 1e-4,
                    "pair {i}"
                );
            }
            assert!((t[i * 3 + row] - want.translation[row]).abs() < 1e-4, "pair {i}");
        }
    }
}

/// `L = sum(R * M) + sum(t * m)` for fixed random `M`, `m`.
fn loss(
    src: &[f64],
    tgt: &[f64],
    w: &[f64],
    k: usize,
    mix: &[f64],
    device: &Device,
) -> (Tensor<1>, [Tensor<3>; 2], Tensor<2>) {
    let s = tensor(src, [1, k, 3], device, DType::F64).require_grad();
    let g = tensor(tgt, [1, k, 3], device, DType::F64).require_grad();
    let wt = tensor(w, [1, k], device, DType::F64).require_grad();
    let (r, t) = weighted_kabsch(s.clone(), g.clone(), wt.clone());
    let m = tensor(&mix[..9], [1, 3, 3], device, DType::F64);
    let mt = tensor(&mix[9..], [1, 3], device, DType::F64);
    ((r * m).sum() + (t * mt).sum(), [s, g], wt)
}

fn check_gradients(src: &[f64], tgt: &[f64], w: &[f64], label: &str) {
    let device = training_device();
    let k = w.len();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mix: Vec<f64> = (0..12).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (l, [s, g], wt) = loss(src, tgt, w, k, &mix, &device);
    let grads = l.backward();
    let analytic = [
        values(s.grad(&grads).unwrap()),
        values(g.grad(&grads).unwrap()),
        values(wt.grad(&grads).unwrap()),
    ];
    let eval = |src: &[f64], tgt: &[f64], w: &[f64]| values(loss(src, tgt, w, k, &mix, &device).0)[0];
    // The host eigen-solver is accurate to ~1e-11: a step of 1e-5 keeps noise near 1e-6.
    let h = 1e-5;
    for (which, grad) in analytic.iter().enumerate() {
        assert!(grad.iter().all(|v| v.is_finite()), "{label}: non-finite gradient");
        let base = [src.to_vec(), tgt.to_vec(), w.to_vec()];
        for i in 0..base[which].len() {
            let mut plus = base.clone();
            let mut minus = base.clone();
            plus[which][i] += h;
            minus[which][i] -= h;
            let numeric = (eval(&plus[0], &plus[1], &plus[2]) - eval(&minus[0], &minus[1], &minus[2])) / (2.0 * h);
            let tol = 1e-5 * (1.0 + numeric.abs());
            assert!(
                (grad[i] - numeric).abs() < tol,
                "{label}: input {which}[{i}] analytic {} numeric {numeric}",
                grad[i]
            );
        }
    }
}

#[test]
fn gradients_match_central_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for trial in 0..3 {
        let (s, t, w, _) = problem(&mut rng, 8, 0.1, false);
        check_gradients(&flat(&s), &flat(&t), &w, &format!("general {trial}"));
    }
}

#[test]
fn gradients_match_on_near_degenerate_inputs() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // Planar points (one singular value of H vanishes), noise-free.
    let (s, t, w, _) = problem(&mut rng, 8, 0.0, true);
    check_gradients(&flat(&s), &flat(&t), &w, "planar");
    // Isotropic points: coinciding singular values of H.
    let s: Vec<[f64; 3]> = vec![
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
    ];
    let pose = Rigid::from_euler_xyz(0.3, 0.2, -0.4);
    let t: Vec<[f64; 3]> = s
        .iter()
        .map(|p| pose.apply(&nalgebra::Vector3::from(*p)).into())
        .collect();
    check_gradients(&flat(&s), &flat(&t), &[1.0; 6], "isotropic");
    // Tiny weights beside normal ones.
    let (s, t, mut w, _) = problem(&mut rng, 8, 0.05, false);
    w[0] = 1e-9;
    w[3] = 1e-7;
    check_gradients(&flat(&s), &flat(&t), &w, "tiny weights");
}

#[test]
fn degenerate_inputs_stay_finite() {
    let device = training_device();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (s, t, _, _) = problem(&mut rng, 6, 0.0, false);
    // Collinear points: the rotation about the line is not determined.
    let line: Vec<f64> = (0..6).flat_map(|i| [i as f64 * 0.1, i as f64 * 0.2, 0.0]).collect();
    for (src, w, label) in [
        (flat(&s), vec![0.0; 6], "all-zero weights"),
        (line, vec![1.0; 6], "collinear"),
        (flat(&s), vec![1e-30; 6], "1e-30 weights"),
    ] {
        let src_t = tensor(&src, [1, 6, 3], &device, DType::F32).require_grad();
        let w_t = tensor(&w, [1, 6], &device, DType::F32).require_grad();
        let (r, tr) = weighted_kabsch(
            src_t.clone(),
            tensor(&flat(&t), [1, 6, 3], &device, DType::F32),
            w_t.clone(),
        );
        let rv = values(r.clone());
        assert!(rv.iter().chain(&values(tr.clone())).all(|v| v.is_finite()), "{label}");
        let grads = (r.sum() + tr.sum()).backward();
        assert!(
            values(src_t.grad(&grads).unwrap()).iter().all(|v| v.is_finite()),
            "{label}"
        );
        assert!(
            values(w_t.grad(&grads).unwrap()).iter().all(|v| v.is_finite()),
            "{label}"
        );
        if label == "all-zero weights" {
            assert_eq!(rv, vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        }
    }
}
