//! Training, and what training needs: configs, datasets, the data loader, the evaluation
//! protocols and the checkpoints. Registering the user's clouds with a trained model is the
//! pipeline crate's (`superreg-pipeline`); the binaries are `superreg-cli`'s.

/// The version line of every binary and checkpoint: the package version and the commit it was
/// built from (`build.rs`).
pub const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (", env!("SUPERREG_COMMIT"), ")");

pub mod checkpoint;
pub mod config;
pub mod datasets;
pub mod fit_confidence;
pub mod fuzz;
pub mod interrupt;
pub mod job;
pub mod loader;
pub mod pair_loop;
pub mod register_options;
pub mod run;
pub mod score;
pub mod threedmatch_protocol;
pub mod through_register;
pub mod trainer;
