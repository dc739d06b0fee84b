//! Device -> host reads of one training step and one inference on wgpu, counted by the one
//! place reads happen (`superreg_kernels::host`). A binary of its own: the counters are
//! process-wide, and this is its only test.

#![cfg(all(feature = "ndarray", feature = "wgpu"))]

mod common;

use burn::tensor::{Device, DeviceKind, Tensor};
use common::{configs, loss_of, to_batch, two_pairs};
use superreg_kernels::host::{Transfers, floats, reset_transfers, transfers};

/// A training step of two pairs reads the Kabsch blocks (9 values a pair, forward and
/// backward) and one batch of logged scalars; inference reads the Kabsch blocks and the final
/// transform. Nothing else leaves the device: not the features of a KPConv layer, not the
/// correspondences.
#[test]
fn a_training_step_reads_only_the_kabsch_blocks_and_the_logged_scalars() {
    let (cfg, pcfg) = configs();
    let (pyr, poses) = two_pairs(&pcfg);
    let pairs = pyr.iter().collect::<Vec<_>>();
    let gpu = Device::wgpu(DeviceKind::DefaultDevice);

    let device = gpu.clone().autodiff();
    let model = cfg.init(&device);
    let batch = to_batch(&pairs, 2, &device);
    reset_transfers();
    let out = model.forward(&batch);
    let l = loss_of(&model, &out, &poses);
    let logged = Tensor::cat(
        vec![l.total.clone(), l.transform, l.feature, l.overlap_src, l.overlap_tgt],
        0,
    );
    let grads = l.total.backward();
    let scalars = floats(logged);
    let step = transfers();
    assert!(scalars.iter().all(|v| v.is_finite()), "{scalars:?}");
    assert!(
        model.feat_proj.weight.val().grad(&grads).is_some(),
        "the backward pass reached the projection"
    );
    eprintln!("training step: {step:?}");
    assert_eq!(
        step,
        Transfers {
            reads: 3,
            values: 2 * 9 * 2 + 5
        },
        "a training step may read the Kabsch blocks forward and backward and the logged scalars"
    );

    let model = cfg.init(&gpu);
    let batch = to_batch(&pairs, 2, &gpu);
    reset_transfers();
    let out = model.forward(&batch);
    let transform = floats(Tensor::cat(
        vec![out.head.rotation.reshape([2, 9]), out.head.translation],
        1,
    ));
    let inference = transfers();
    eprintln!("inference: {inference:?}");
    assert_eq!(transform.len(), 24);
    assert_eq!(
        inference,
        Transfers {
            reads: 2,
            values: 2 * 9 + 24
        },
        "inference may read the Kabsch blocks and the final transform"
    );
}
