//! `gather_rows` against burn's `select` on a padded matrix, forward and gradient, on the
//! test backend: burn-ndarray in the workspace's tests, the Cube backend with `--features
//! wgpu` (CI runs it on Mesa's software Vulkan driver, `.ci/run`).
//!
//! The gradient of a source row is a sum over the slots that read it, and the two routines add
//! in different orders, so they agree only to f32 rounding: both are checked against the sum in
//! f64 within the bound of a sum of `k` terms, `k * eps * sum |terms|`. The inputs come from a
//! fixed seed, so a failure repeats.

use burn::tensor::{Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use superreg_kernels::gather::{RowGather, gather_rows};
use superreg_kernels::host::{floats, index_tensor};

/// Source rows of the tests' matrix.
const S: usize = 6;

/// Repeated indices, a source row nobody reads (4), and empty slots (index `S`); and with
/// row 1 read 40 times, so that its sums take two stages.
#[test]
fn gather_rows_forward_and_backward_equal_burns_select() {
    let short = vec![2, 0, 6, 2, 5, 2, 0, 6, 1, 3, 2];
    let long: Vec<u32> = short
        .iter()
        .copied()
        .chain(std::iter::repeat_n(1, 40))
        .chain([6, 0])
        .collect();
    for index in [short, long] {
        compare(&index);
    }
}

fn compare(index: &[u32]) {
    let device = superreg_kernels::training_device();
    let c = 5;
    let mut rng = ChaCha8Rng::seed_from_u64(index.len() as u64);
    let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0) * 1.7).collect() };
    let f = Tensor::<2>::from_floats(TensorData::new(draw(S * c), [S, c]), &device);
    let w_host = draw(index.len() * c);
    let w = Tensor::<2>::from_floats(TensorData::new(w_host.clone(), [index.len(), c]), &device);
    let g = RowGather::new(index, S, &device);
    let ours_in = f.clone().require_grad();
    let ours = gather_rows(ours_in.clone(), &g);
    let theirs_in = f.require_grad();
    let padded = Tensor::cat(vec![theirs_in.clone(), Tensor::zeros([1, c], &device)], 0);
    let theirs = padded.select(0, index_tensor(index, &device));
    assert_eq!(floats::<2>(ours.clone()), floats::<2>(theirs.clone()));
    let (ga, gb) = ((ours * w.clone()).sum().backward(), (theirs * w).sum().backward());
    let da: Vec<f32> = floats(ours_in.grad(&ga).unwrap());
    let db: Vec<f32> = floats(theirs_in.grad(&gb).unwrap());
    let (mut exact, mut magnitude, mut terms) = (vec![0f64; S * c], vec![0f64; S * c], [0usize; S]);
    for (slot, &row) in index.iter().enumerate() {
        let row = row as usize;
        if row == S {
            continue;
        }
        terms[row] += 1;
        for j in 0..c {
            exact[row * c + j] += w_host[slot * c + j] as f64;
            magnitude[row * c + j] += (w_host[slot * c + j] as f64).abs();
        }
    }
    for (i, want) in exact.iter().enumerate() {
        let bound = terms[i / c].max(1) as f64 * f32::EPSILON as f64 * magnitude[i].max(1.0);
        for (who, got) in [("gather_rows", da[i]), ("burn's select", db[i])] {
            assert!(
                (got as f64 - want).abs() <= bound,
                "{who}: row {} channel {}: {got} against {want} (bound {bound:.1e})",
                i / c,
                i % c
            );
        }
    }
    assert!(
        da[4 * c..5 * c].iter().all(|v| *v == 0.0),
        "an unread row has no gradient"
    );
}
