//! What every binary shares around its work: the allocator setting, logging, and how an error
//! reaches the user. A user error (a missing file, a bad value) is one line, each cause said
//! once, and never a backtrace, whatever `RUST_BACKTRACE` says: anyhow would print one from
//! `main`'s `Result`, which reads as a crash. Bugs still panic, and the panic hook keeps its
//! backtrace. A run stopped by Ctrl-C exits with 130 after its message. The binaries themselves
//! (`src/bin`) parse their arguments and hand over to the training crate or the pipeline.

use std::process::ExitCode;

use superreg_train::interrupt::{EXIT_STATUS, Interrupted};

pub mod inspect;
pub mod logging;

/// mimalloc, not the system allocator: the model's large temporaries (attention blocks,
/// gathered neighbourhoods) are freed and allocated again on every layer. glibc returns them to
/// the system and maps fresh zero pages for the next one; the first write to such a page is a
/// copy-on-write fault with a TLB shoot-down on every core, which was a third of a 3DMatch
/// pair's time (`BENCHMARKS.md`, "Whole network forward, one pair"). mimalloc keeps and reuses the memory.
#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Tells mimalloc to keep freed memory instead of returning it to the system after 10 ms
/// (its default), for the same reason as above: a forward pass frees and reallocates tens of
/// MiB per layer, and every page handed back comes back as a zeroed page fault (`perf` gave
/// the kernel's page clearing ~16 % of a 3DMatch pair). The resident size stays at the
/// process's peak instead of shrinking between passes. `MIMALLOC_PURGE_DELAY` in the
/// environment still overrides it. Every binary calls it first; without the `mimalloc`
/// feature (the Python module) it does nothing.
pub fn keep_freed_memory() {
    #[cfg(feature = "mimalloc")]
    keep_freed_mimalloc_memory();
}

#[cfg(feature = "mimalloc")]
fn keep_freed_mimalloc_memory() {
    /// `mi_option_purge_delay` in mimalloc's `mi_option_t` (v2 and v3).
    const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets one of mimalloc's options; -1 means "never purge".
        unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, -1) };
    }
}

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

/// The version line of every binary: the package version and the commit it was built from.
pub use superreg_train::VERSION;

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
