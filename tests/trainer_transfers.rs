//! Device -> host reads of the trainer's own step on wgpu (`Trainer::step`: forward, losses,
//! backward, gradient norm, clipping, AdamW), counted by the one place reads happen
//! (`superreg_kernels::host`). The model crate's transfer test counts a step written by hand;
//! this one holds the trainer to the same bound. A binary of its own: the counters are
//! process-wide. CI runs it on Mesa's software Vulkan driver (`.ci/run`).

#![cfg(feature = "wgpu")]

mod common;

use superreg_data::demo::{DemoDataset, Split};
use superreg_kernels::host::{Transfers, reset_transfers, transfers};
use superreg_train::config::Config;
use superreg_train::loader::prepare;
use superreg_train::trainer::Trainer;

#[test]
fn wgpu_trainer_step_reads_the_kabsch_blocks_and_one_logged_tensor() {
    let text = format!(
        "seed = 5\n[preprocessing]\nfirst_subsampling_dl = 0.08\nvoxelize_input = false\nnum_levels = 2\nconv_radius = 2.5\nkp_extent = 2.0\nneighborhood_limits = [16, 16]\n{}",
        common::TINY_MODEL
    );
    let cfg = Config::parse(&text).unwrap();
    let data = DemoDataset::new(Split::Train, 4, 3, 0.7);
    let batch = prepare(&data, &[(0, 1), (1, 2)], &cfg.pyramid(), 0.04).unwrap();
    let mut trainer = Trainer::new(cfg);
    assert_eq!(superreg_model::BACKEND, "wgpu");
    // The first step creates the optimizer's state; the bound holds for every step after it.
    assert!(!trainer.step(&batch, 1e-4).unwrap().skipped);
    reset_transfers();
    let step = trainer.step(&batch, 1e-4).unwrap();
    let counted = transfers();
    eprintln!("Trainer::step on wgpu: {counted:?}");
    assert!(
        !step.skipped && step.loss.is_finite() && step.grad_norm > 0.0,
        "{step:?}"
    );
    assert_eq!(step.pairs, 2);
    // The 3x3 Kabsch blocks of the 2 pairs in the forward pass and again in its backward,
    // then one tensor: 5 loss terms, the 2 poses (9 + 3 values each) and the gradient norm.
    assert_eq!(
        counted,
        Transfers {
            reads: 3,
            values: 2 * 9 + 2 * 9 + (5 + 2 * 12 + 1)
        },
        "a training step may read the Kabsch blocks forward and backward and its logged values"
    );
}
