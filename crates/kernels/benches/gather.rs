//! `cargo bench -p superreg-kernels --bench gather [--features wgpu]`: the backward of the
//! device path's neighbour gather, burn's `select` (whose backward is `select_assign`, one
//! thread per channel over every row on the Cube backends) against [`gather_rows`] (a gather
//! by the inverse lists and a sum), forward + backward of `sum(w * gather(f))`, at the sizes
//! of a KPConv level (`S` points, `L` neighbours, `C` channels), on the training device.

#[path = "../../../tests/common/timing.rs"]
mod timing;

use burn::tensor::{Distribution, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_kernels::gather::{RowGather, gather_rows};
use superreg_kernels::host::{floats, index_tensor};
use superreg_kernels::{BACKEND, training_device};
use timing::median_ms;

fn main() {
    let device = training_device();
    println!("backend {BACKEND}: forward + backward of a neighbour gather, ms (median)");
    println!(
        "{:>7} {:>4} {:>4} {:>10} {:>12}",
        "S", "L", "C", "select", "gather_rows"
    );
    for (s, l, c) in [(2_000, 20, 16), (8_000, 30, 32), (16_000, 30, 32)] {
        // Neighbours near each point (a band of the index, as a kd-tree's order gives), a
        // tenth of the slots empty.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let index: Vec<u32> = (0..s * l)
            .map(|r| {
                if rng.random_bool(0.1) {
                    s as u32
                } else {
                    ((r / l) as i64 + rng.random_range(-40..=40)).clamp(0, s as i64 - 1) as u32
                }
            })
            .collect();
        let f = Tensor::<2>::random([s, c], Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<2>::random([s * l, c], Distribution::Normal(0.0, 1.0), &device);
        let gather = RowGather::new(&index, s, &device);
        let idx = index_tensor(&index, &device);
        let run = |ours: bool| {
            let x = f.clone().require_grad();
            let g = if ours {
                gather_rows(x.clone(), &gather)
            } else {
                Tensor::cat(vec![x.clone(), Tensor::zeros([1, c], &device)], 0).select(0, idx.clone())
            };
            let grads = (g * w.clone()).sum().backward();
            // One value read back waits for the device.
            floats::<1>(x.grad(&grads).unwrap().slice([0..1, 0..1]).reshape([1]))
        };
        let (a, b) = (run(true)[0], run(false)[0]);
        assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{a} against {b}");
        let repeats = 5;
        let old = median_ms(repeats, || {
            run(false);
        });
        let new = median_ms(repeats, || {
            run(true);
        });
        println!("{s:>7} {l:>4} {c:>4} {old:>10.1} {new:>12.1}");
    }
}
