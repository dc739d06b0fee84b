//! The axis reductions of `superreg_kernels::reduce` against f64 sums on the host, forward and
//! gradient, along axes of a cloud's size: burn-ndarray in the workspace's tests; with
//! `--features wgpu` the Cube routine of the unfused GPU build (CI runs it on Mesa's software
//! Vulkan driver, `.ci/run`).

use burn::tensor::{Distribution, Tensor};
use superreg_kernels::host::floats;
use superreg_kernels::reduce::{max_dim_detached, max_dim_with_indices, mean, mean_dim, sum_dim};
use superreg_kernels::training_device;

fn close(got: &[f32], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (*g as f64 - w).abs() <= 2e-5 * w.abs().max(1.0),
            "{what}[{i}]: {g} against {w}"
        );
    }
}

/// A 40,000-point cloud's 6 channels reduced over the points (an instance norm's means), rows
/// of 1,500 superpoints (a softmax's), the mean of everything (a loss) and the maxima, with the
/// gradients of the sums and means (the output gradient broadcast over the axis).
#[test]
fn reductions_along_cloud_sized_axes_match_f64() {
    let device = training_device();
    let (n, c) = (40_000, 6);
    let x = Tensor::<2>::random([n, c], Distribution::Normal(3.0, 2.0), &device);
    let host: Vec<f64> = floats::<2>(x.clone()).iter().map(|v| *v as f64).collect();
    let h = &host;
    let column = |j: usize| (0..n).map(move |i| h[i * c + j]);
    let sums: Vec<f64> = (0..c).map(|j| column(j).sum()).collect();
    close(&floats::<2>(sum_dim(x.clone(), 0)), &sums, "sum over points");
    let means: Vec<f64> = sums.iter().map(|s| s / n as f64).collect();
    let xg = x.clone().require_grad();
    let m = mean_dim(xg.clone(), 0);
    close(&floats::<2>(m.clone()), &means, "mean over points");
    let w: Vec<f32> = (0..c).map(|j| j as f32 - 2.5).collect();
    let wt = Tensor::<2>::from_floats(burn::tensor::TensorData::new(w.clone(), [1, c]), &device);
    let grads = (m * wt).sum().backward();
    let want: Vec<f64> = (0..n * c).map(|k| w[k % c] as f64 / n as f64).collect();
    close(
        &floats::<2>(xg.grad(&grads).unwrap()),
        &want,
        "gradient of the mean over points",
    );
    let maxima: Vec<f64> = (0..c).map(|j| column(j).fold(f64::MIN, f64::max)).collect();
    close(
        &floats::<2>(max_dim_detached(x.clone(), 0)),
        &maxima,
        "maximum over points",
    );
    let all = xg.clone();
    let g = (mean(all.clone()) * 2.0).backward();
    close(
        &floats::<1>(mean(x.clone())),
        &[host.iter().sum::<f64>() / (n * c) as f64],
        "mean of all",
    );
    close(
        &floats::<2>(all.grad(&g).unwrap()),
        &vec![2.0 / (n * c) as f64; n * c],
        "gradient of the mean of all",
    );

    let (rows, len) = (160, 1_500);
    let y = x.slice([0..rows * len / c, 0..c]).reshape([rows, len]);
    let yh: Vec<f64> = floats::<2>(y.clone()).iter().map(|v| *v as f64).collect();
    let yg = y.require_grad();
    let s = sum_dim(yg.clone(), 1);
    let row_sums: Vec<f64> = yh.chunks(len).map(|r| r.iter().sum()).collect();
    close(&floats::<2>(s.clone()), &row_sums, "sum over a row of superpoints");
    let grads = (s * 0.5).sum().backward();
    close(
        &floats::<2>(yg.grad(&grads).unwrap()),
        &vec![0.5; rows * len],
        "gradient of the row sum",
    );
    let row_max: Vec<f64> = yh
        .chunks(len)
        .map(|r| r.iter().copied().fold(f64::MIN, f64::max))
        .collect();
    close(
        &floats::<2>(max_dim_detached(yg.clone(), 1)),
        &row_max,
        "maximum over a row",
    );

    // The correspondences' maxima of a block of scores, by rows and by columns, with the
    // gradient at the maximal entry (the weights of the matching are these maxima).
    for dim in [0, 1] {
        let (max, index) = max_dim_with_indices(yg.clone(), dim);
        let index: Vec<i64> = index.into_data().convert::<i64>().try_to_vec::<i64>().unwrap();
        let (outer, inner) = if dim == 1 { (rows, len) } else { (len, rows) };
        let at = |o: usize, i: usize| if dim == 1 { o * len + i } else { i * len + o };
        let (mut want, mut pos) = (Vec::new(), Vec::new());
        for o in 0..outer {
            let best = (0..inner).fold(0, |b, i| if yh[at(o, i)] > yh[at(o, b)] { i } else { b });
            want.push(yh[at(o, best)]);
            pos.push(best as i64);
        }
        close(&floats::<2>(max.clone()), &want, "maxima of a block");
        assert_eq!(index, pos, "positions of the maxima along {dim}");
        let grads = max.sum().backward();
        let mut g = vec![0.0; rows * len];
        for (o, &p) in pos.iter().enumerate() {
            g[at(o, p as usize)] = 1.0;
        }
        close(&floats::<2>(yg.grad(&grads).unwrap()), &g, "gradient of the maxima");
    }
}

/// Negative values (a maximum's identity is not zero), a length that no cube size divides,
/// and views: a slice at an offset, and its transpose.
#[test]
fn reductions_along_views_of_negative_values_match_f64() {
    let device = training_device();
    let (n, c) = (1_237, 9);
    let x = Tensor::<2>::random([n + 50, c + 3], Distribution::Normal(-40.0, 3.0), &device);
    let view = x.slice([50..n + 50, 3..c + 3]);
    let host: Vec<f64> = floats::<2>(view.clone()).iter().map(|v| *v as f64).collect();
    for dim in [0, 1] {
        let (outer, inner) = if dim == 0 { (c, n) } else { (n, c) };
        let at = |o: usize, i: usize| if dim == 0 { i * c + o } else { o * c + i };
        let sums: Vec<f64> = (0..outer).map(|o| (0..inner).map(|i| host[at(o, i)]).sum()).collect();
        let maxima: Vec<f64> = (0..outer)
            .map(|o| (0..inner).map(|i| host[at(o, i)]).fold(f64::MIN, f64::max))
            .collect();
        for (what, t) in [
            ("slice", view.clone()),
            ("transposed back", view.clone().transpose().transpose()),
        ] {
            close(
                &floats::<2>(sum_dim(t.clone(), dim)),
                &sums,
                &format!("{what}: sums along {dim}"),
            );
            close(
                &floats::<2>(max_dim_detached(t.clone(), dim)),
                &maxima,
                &format!("{what}: maxima along {dim}"),
            );
            let (max, index) = max_dim_with_indices(t.clone(), dim);
            close(
                &floats::<2>(max),
                &maxima,
                &format!("{what}: maxima with positions along {dim}"),
            );
            let index: Vec<i64> = index.into_data().convert::<i64>().try_to_vec::<i64>().unwrap();
            for (o, &p) in index.iter().enumerate() {
                assert_eq!(host[at(o, p as usize)], maxima[o], "{what}: position {o} along {dim}");
            }
        }
        let t = view.clone().transpose();
        let other = 1 - dim;
        close(
            &floats::<2>(sum_dim(t.clone(), other)),
            &sums,
            &format!("transposed: sums along {other}"),
        );
        close(
            &floats::<2>(max_dim_detached(t, other)),
            &maxima,
            &format!("transposed: maxima along {other}"),
        );
    }
}
