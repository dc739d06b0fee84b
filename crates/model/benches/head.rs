//! `cargo bench -p superreg-model --bench head`: the registration head (global-softmax
//! matching + top-15 % filter + weighted Kabsch) for B = 4 pairs of 1,000 superpoints with
//! d = 256, forward + backward on the training device, and inference with the correlation
//! filter against inference with RANSAC.

use std::hint::black_box;
#[path = "../../../tests/common/timing.rs"]
mod timing;

use timing::median_ms;

use burn::tensor::{Distribution, Tensor};
use superreg_model::filter::{Filter, FilterConfig};
use superreg_model::{BACKEND, HeadConfig, inference_device, training_device};

fn main() {
    let (b, m, n, d) = (4, 1000, 1000, 256);
    println!("backend {BACKEND}, B = {b}, M' = N' = {m}, d = {d}");
    let lengths = vec![m; b];
    let run = |filters: FilterConfig, train: bool, repeats: usize| {
        let device = if train { training_device() } else { inference_device() };
        let head = HeadConfig {
            filters,
            ..Default::default()
        }
        .init(0, &device);
        let fx = Tensor::<3>::random([b, m, d], Distribution::Normal(0.0, 1.0), &device);
        let fy = Tensor::<3>::random([b, n, d], Distribution::Normal(0.0, 1.0), &device);
        let px = Tensor::<3>::random([b, m, 3], Distribution::Uniform(-1.0, 1.0), &device);
        let py = Tensor::<3>::random([b, n, 3], Distribution::Uniform(-1.0, 1.0), &device);
        let fx = if train { fx.require_grad() } else { fx };
        let (ox, oy) = (Tensor::<2>::ones([b, m], &device), Tensor::<2>::ones([b, n], &device));
        median_ms(repeats, || {
            let out = head.forward(
                fx.clone(),
                fy.clone(),
                &px,
                &py,
                [&lengths, &lengths],
                [&ox, &oy],
                false,
            );
            if train {
                let grads = (out.rotation.sum() + out.translation.sum()).backward();
                black_box(fx.grad(&grads));
            } else {
                black_box(out.rotation.into_data());
            }
        })
    };
    // Context: the two passes over [B, M', N'] that dominate.
    let device = inference_device();
    let fx = Tensor::<3>::random([b, m, d], Distribution::Normal(0.0, 1.0), &device);
    let fy = Tensor::<3>::random([b, n, d], Distribution::Normal(0.0, 1.0), &device).swap_dims(1, 2);
    let mm = median_ms(9, || {
        black_box(fx.clone().matmul(fy.clone()));
    });
    let scores = fx.clone().matmul(fy.clone());
    let sm = median_ms(9, || {
        black_box(superreg_kernels::softmax::softmax(scores.clone(), 2));
    });
    println!("context: F_x F_y^T matmul {mm:.1} ms, softmax over [4, 1000, 1000] {sm:.1} ms");
    let train = run(FilterConfig::default(), true, 9);
    println!("matcher + top-15 % + Kabsch, forward + backward: {train:.1} ms");
    let infer = run(FilterConfig::default(), false, 9);
    println!("matcher + top-15 % + Kabsch, inference: {infer:.1} ms");
    let ransac = FilterConfig {
        filter: Filter::Ransac,
        ransac_iterations: 1000,
        ransac_threshold: 0.1,
        ..Default::default()
    };
    let r = run(ransac, false, 5);
    println!(
        "matcher + RANSAC (1,000 iterations, all correspondences), inference: {r:.1} ms ({:.2}x)",
        r / infer
    );
    let ransac15 = FilterConfig {
        ransac_top_k: Some(0.15),
        ..ransac
    };
    let r15 = run(ransac15, false, 5);
    println!(
        "matcher + top-15 % + RANSAC, inference: {r15:.1} ms ({:.2}x)",
        r15 / infer
    );
}
