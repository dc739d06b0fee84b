//! Configs, evaluation protocols and the command-line tools of superreg (`inspect`, `eval`).

pub mod config;
pub mod inspect;
pub mod logging;
pub mod protocol_eval;
