//! What every binary shares around its work: the allocator setting, logging, and how an error
//! reaches the user. A user error (a missing file, a bad value) is one line, each cause said
//! once, and never a backtrace, whatever `RUST_BACKTRACE` says: anyhow would print one from
//! `main`'s `Result`, which reads as a crash. Bugs still panic, and the panic hook keeps its
//! backtrace. A run stopped by Ctrl-C exits with 130 after its message.

use std::process::ExitCode;

use crate::interrupt::{EXIT_STATUS, Interrupted};

/// The error's chain as one line, a cause left out when the message before already says it
/// (an I/O error quoted by its context, for one).
pub fn message(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let c = cause.to_string();
        let c = c.trim();
        if c.is_empty() || out.contains(c) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(c);
    }
    out
}

/// Runs a binary's body and turns its result into the exit status.
pub fn main(body: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    crate::keep_freed_memory();
    crate::logging::init();
    match body() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            if e.downcast_ref::<Interrupted>().is_some() {
                eprintln!("{}", message(&e));
                return ExitCode::from(EXIT_STATUS);
            }
            eprintln!("error: {}", message(&e));
            ExitCode::FAILURE
        }
    }
}

/// `--x VALUE` for a length, a distance or a threshold: a finite number above 0 (clap names
/// the flag in the error).
pub fn positive(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        Ok(_) => Err(format!("must be a finite number above 0, got `{s}`")),
        Err(_) => Err(format!("not a number: `{s}`")),
    }
}

/// `--x N` for a count: a whole number of at least 1.
pub fn count(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(v) if v > 0 => Ok(v),
        _ => Err(format!("must be a whole number of at least 1, got `{s}`")),
    }
}

/// The values `--matcher` and `--filter` take (the config's `matcher.kind`, `matcher.filter`).
pub const MATCHERS: [&str; 3] = ["global_softmax", "dual_softmax", "sinkhorn"];
pub const FILTERS: [&str; 3] = ["top_k", "none", "ransac"];

/// `--set` values for the flags that stand for config keys.
pub fn flag_sets(
    matcher: Option<&str>,
    filter: Option<&str>,
    precision: Option<superreg_kernels::precision::Precision>,
) -> Vec<String> {
    let mut sets = Vec::new();
    sets.extend(matcher.map(|m| format!("matcher.kind=\"{m}\"")));
    sets.extend(filter.map(|f| format!("matcher.filter=\"{f}\"")));
    sets.extend(precision.map(|p| format!("model.precision=\"{}\"", p.name())));
    sets
}

/// Refuses a `--precision` this build cannot run on `device`, naming the flag.
pub fn check_precision(
    precision: Option<superreg_kernels::precision::Precision>,
    device: &burn::tensor::Device,
) -> anyhow::Result<()> {
    if let Some(p) = precision
        && !p.supported_on(device)
    {
        anyhow::bail!(
            "--precision {}: this build's `{}` backend has no such arithmetic on this machine; use f32 (on the CPU, bf16 needs AVX-512 BF16; f16 runs on GPU backends)",
            p.name(),
            superreg_model::BACKEND
        );
    }
    Ok(())
}

/// The version line of every binary: the package version and the commit it was built from.
pub const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (", env!("SUPERREG_COMMIT"), ")");

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;

    #[test]
    fn numbers_are_refused_by_what_they_must_be() {
        assert_eq!(positive("0.05"), Ok(0.05));
        for bad in ["nan", "0", "-1", "inf", "x"] {
            assert!(positive(bad).is_err(), "{bad}");
        }
        assert_eq!(count("3"), Ok(3));
        assert!(count("0").is_err() && count("-2").is_err());
    }

    #[test]
    fn each_cause_is_said_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file or directory (os error 2)");
        let e = Err::<(), _>(io)
            .context("a.ply: cannot read: No such file or directory (os error 2)")
            .context("source cloud")
            .unwrap_err();
        assert_eq!(
            message(&e),
            "source cloud: a.ply: cannot read: No such file or directory (os error 2)"
        );
        let e = anyhow::anyhow!("inner").context("outer");
        assert_eq!(message(&e), "outer: inner");
    }
}
