//! Configs, the data-to-batch pipeline, evaluation protocols and the command-line tools of
//! superreg (`inspect`, `eval`, `bench`).

pub mod config;
pub mod inspect;
pub mod logging;
pub mod pipeline;
pub mod protocol_eval;
