//! What the attention keeps from its forward pass for its backward, read from the device
//! allocator (`--features wgpu`; CI runs it on Mesa's software Vulkan driver, `.ci/run`).
//! The recorded attention keeps its inputs and recomputes the probabilities in the backward,
//! so a forward adds its output and nothing of the `[B, H, N, M]` scores' size; the same
//! attention composed op by op keeps the probability map. Gradients of both agree.
#![cfg(feature = "wgpu")]

use burn::tensor::{Device, Distribution, Tensor};
use superreg_kernels::attention::attention;
use superreg_kernels::host::floats;
use superreg_kernels::precision::Precision;
use superreg_kernels::softmax::masked_softmax;
use superreg_kernels::{device_memory, training_device};

const B: usize = 2;
const N: usize = 192;
const D: usize = 32;
const HEADS: usize = 4;
const F32: u64 = 4;

/// Live bytes on the device once the queued work is done.
fn in_use(device: &Device) -> u64 {
    device.sync().unwrap();
    device_memory(device).expect("a GPU device reports its memory").in_use
}

/// The attention from reshapes, swaps, batched matmuls and the masked softmax, each recorded
/// by autodiff on its own.
fn composed(q: Tensor<3>, k: Tensor<3>, v: Tensor<3>, lengths: &[usize]) -> Tensor<3> {
    let dh = D / HEADS;
    let split = |x: Tensor<3>| x.reshape([B, N, HEADS, dh]).swap_dims(1, 2);
    let qh = split(q).mul_scalar(1.0 / (dh as f64).sqrt());
    let w = masked_softmax(qh.matmul(split(k).swap_dims(2, 3)), lengths.to_vec());
    w.matmul(split(v)).swap_dims(1, 2).reshape([B, N, D])
}

#[test]
fn wgpu_attention_keeps_no_probability_map() {
    let device = training_device();
    let lengths = [N, N - 40];
    let values: Vec<Tensor<3>> = (0..3)
        .map(|_| Tensor::<3>::random([B, N, D], Distribution::Normal(0.0, 1.0), &device))
        .collect();
    // Leaves of their own for each of the two graphs.
    let leaves = || -> Vec<Tensor<3>> { values.iter().map(|v| v.clone().require_grad()).collect() };
    let (inputs, reference) = (leaves(), leaves());
    let weight = Tensor::<3>::random([B, N, D], Distribution::Normal(0.0, 1.0), &device);
    // The output and the scaled queries are one `[B, N, D]` each.
    let output = (B * N * D) as u64 * F32;
    let probabilities = (B * HEADS * N * N) as u64 * F32;

    let before = in_use(&device);
    let ours = attention(
        inputs[0].clone(),
        inputs[1].clone(),
        inputs[2].clone(),
        HEADS,
        &lengths,
        Precision::F32,
    );
    let kept_ours = in_use(&device) - before;
    let before = in_use(&device);
    let theirs = composed(
        reference[0].clone(),
        reference[1].clone(),
        reference[2].clone(),
        &lengths,
    );
    let kept_theirs = in_use(&device) - before;
    println!(
        "kept by a forward: {kept_ours} B recorded, {kept_theirs} B composed (output {output} B, probabilities {probabilities} B)"
    );
    // Ours: the output (its inputs are kept, but they are alive anyway) and a few small
    // buffers (2 kB on lavapipe), nothing of the map's order.
    assert!(
        kept_ours >= output && kept_ours < output + probabilities / 64,
        "{kept_ours} B: the recorded attention keeps more than its output"
    );
    // Composed: the output, the probabilities and the scaled queries at least.
    assert!(
        kept_theirs >= 2 * output + probabilities,
        "{kept_theirs} B: the counter misses the map"
    );

    let host = |t: Tensor<3>| floats::<3>(t);
    let gap = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(gap(&host(ours.clone()), &host(theirs.clone())) < 1e-5);
    let g_ours = (ours * weight.clone()).sum().backward();
    let g_theirs = (theirs * weight).sum().backward();
    for (name, (x, r)) in ["q", "k", "v"].iter().zip(inputs.iter().zip(&reference)) {
        let (a, b) = (host(x.grad(&g_ours).unwrap()), host(r.grad(&g_theirs).unwrap()));
        let scale = b.iter().fold(0.0f32, |s, v| s.max(v.abs()));
        assert!(scale > 0.0, "{name}: no gradient");
        assert!(gap(&a, &b) < 1e-4 * scale.max(1.0), "{name}: gradients differ");
    }
}
