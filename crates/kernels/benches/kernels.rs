//! `cargo bench -p superreg-kernels --bench kernels`: the transformer's products at the 3DMatch
//! model's sizes (1,445 superpoints a cloud, or `KERNELS_N`; d = 256, 8 heads, d_ff = 1,024) on the inference
//! device, as milliseconds and GFLOP/s: a linear layer, the feed-forward's first layer and
//! one multi-head attention. The arithmetic ceiling of the machine is the yardstick (see
//! `BENCHMARKS.md`).

use std::hint::black_box;

use rayon::prelude::*;
#[path = "../../../tests/common/timing.rs"]
mod timing;

use timing::median_ms;

use burn::tensor::{Distribution, Tensor};
use superreg_kernels::attention::attention;
use superreg_kernels::gemm::{self, Arith, Epilogue, Strided};
use superreg_kernels::init::Seeder;
use superreg_kernels::precision::{Precision, linear};
use superreg_kernels::{BACKEND, inference_device};

fn main() {
    // `KERNELS_N=512` for the ModelNet model's superpoints (its d_ff is the same).
    let n = std::env::var("KERNELS_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1445);
    let (d, heads, d_ff) = (256, 8, 1024);
    let device = inference_device();
    println!("backend {BACKEND}, N = {n}, d = {d}, heads = {heads}, d_ff = {d_ff}");
    let report = |name: &str, flop: f64, ms: f64| {
        println!("{name:<28} {ms:8.2} ms {:8.1} GFLOP/s", flop / ms / 1e6);
    };
    let mut seeder = Seeder::new(1);
    let x = Tensor::<3>::random([1, n, d], Distribution::Normal(0.0, 1.0), &device);
    let precisions = [Precision::F32, Precision::Bf16];
    for (d_in, d_out) in [(d, d), (d, d_ff), (d_ff, d)] {
        let layer = seeder.linear(d_in, d_out, true, &device);
        let x = Tensor::<3>::random([1, n, d_in], Distribution::Normal(0.0, 1.0), &device);
        let flop = 2.0 * (n * d_in * d_out) as f64;
        let ms = median_ms(20, || {
            black_box(layer.forward(x.clone()).into_data());
        });
        report(&format!("linear {d_in} -> {d_out} (burn)"), flop, ms);
        for p in precisions.iter().filter(|p| p.supported_on(&device)) {
            let ms = median_ms(20, || {
                black_box(linear(&layer, x.clone(), *p).into_data());
            });
            report(&format!("linear {d_in} -> {d_out} ({})", p.name()), flop, ms);
        }
    }
    // The host GEMM alone, on slices (no tensor reads or writes).
    for (m, k, nn) in [(n, d, d), (n, d, d_ff), (n, d_ff, d)] {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 17) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * nn).map(|i| (i % 13) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * nn];
        for arith in [Arith::F32, Arith::Bf16].into_iter().filter(|a| a.available()) {
            let ms = median_ms(20, || {
                gemm::matmul(
                    arith,
                    (m, nn, k),
                    Strided::row_major(&a, k),
                    Strided::row_major(&b, nn),
                    &mut c,
                    Epilogue::default(),
                );
                black_box(&c);
            });
            report(&format!("gemm {m}x{k}x{nn} ({arith:?})"), 2.0 * (m * k * nn) as f64, ms);
        }
        // The candidate crate (its AVX2 / FMA kernels on stable Rust; no `rayon` feature in
        // this build), for the same product: one call per thread on its share of the rows.
        let ms = median_ms(20, || {
            let share = m.div_ceil(rayon::current_num_threads());
            c.par_chunks_mut(share * nn).enumerate().for_each(|(t, c)| {
                let rows = c.len() / nn;
                // SAFETY: row-major `[rows, k]` (from row `t * share`), `[k, nn]` and `[rows, nn]`.
                unsafe {
                    ::gemm::gemm(
                        rows,
                        nn,
                        k,
                        c.as_mut_ptr(),
                        1,
                        nn as isize,
                        false,
                        a[t * share * k..].as_ptr(),
                        1,
                        k as isize,
                        b.as_ptr(),
                        1,
                        nn as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        ::gemm::Parallelism::None,
                    )
                }
            });
            black_box(&c);
        });
        report(&format!("gemm crate {m}x{k}x{nn}"), 2.0 * (m * k * nn) as f64, ms);
    }
    let (q, k, v) = (x.clone(), x.clone() * 0.5, x.clone() * 2.0);
    for p in precisions.iter().filter(|p| p.supported_on(&device)) {
        let ms = median_ms(10, || {
            black_box(attention(q.clone(), k.clone(), v.clone(), heads, &[n], *p).into_data());
        });
        report(
            &format!("attention {n} x {n} ({})", p.name()),
            4.0 * (n * n * d) as f64,
            ms,
        );
    }
}
