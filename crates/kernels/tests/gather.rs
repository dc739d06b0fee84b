//! `gather_rows` against burn's `select` on a padded matrix, forward and gradient, on the
//! test backend: burn-ndarray in the workspace's tests, the Cube backend with `--features
//! wgpu` (CI runs it on Mesa's software Vulkan driver, `.ci/run`).

use burn::tensor::{Distribution, Tensor};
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
    let f = Tensor::<2>::random([S, c], Distribution::Normal(0.0, 1.0), &device);
    let w = Tensor::<2>::random([index.len(), c], Distribution::Normal(0.0, 1.0), &device);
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
    for (i, (a, b)) in da.iter().zip(&db).enumerate() {
        assert!(
            (a - b).abs() <= 1e-6 * b.abs().max(1.0),
            "row {} channel {}: {a} against {b}",
            i / c,
            i % c
        );
    }
    assert!(
        da[4 * c..5 * c].iter().all(|v| *v == 0.0),
        "an unread row has no gradient"
    );
}
