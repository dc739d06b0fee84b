//! Configs, the data-to-batch pipeline, evaluation protocols and the command-line tools of
//! superreg (`train`, `inspect`, `eval`, `bench`).

pub mod benchmark;
pub mod checkpoint;
pub mod config;
pub mod datasets;
pub mod inspect;
pub mod loader;
pub mod logging;
pub mod pictures;
pub mod pipeline;
pub mod progress;
pub mod register;
pub mod score;
pub mod threedmatch_protocol;
pub mod trainer;
