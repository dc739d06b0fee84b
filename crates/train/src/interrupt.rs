//! Ctrl-C during a run. A training run of minutes or hours must not lose its steps to one key:
//! the first SIGINT only raises a flag, which the training loop reads at every step boundary
//! (and after a validation in progress), writes `last.ckpt` at that step and stops with
//! [`Interrupted`], which the binaries turn into a message naming the resume command and exit
//! status 130. A second SIGINT quits at once, for a user who does not want to wait.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Result;

static REQUESTED: AtomicBool = AtomicBool::new(false);

/// Exit status of a run stopped by SIGINT (128 + the signal's number, as shells report it).
pub const EXIT_STATUS: u8 = 130;

/// Installs the handler (once per process; later calls do nothing).
pub fn install() -> Result<()> {
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    let mut result = Ok(());
    INSTALLED.call_once(|| {
        result = ctrlc::set_handler(|| {
            if REQUESTED.swap(true, Ordering::SeqCst) {
                eprintln!("\nsecond interrupt: quitting now (the steps since the last checkpoint are lost)");
                std::process::exit(EXIT_STATUS as i32);
            }
            eprintln!("\ninterrupt: stopping at the end of this step (Ctrl-C again to quit at once)");
        });
    });
    result.map_err(|e| anyhow::anyhow!("cannot install the Ctrl-C handler: {e}"))
}

/// Asks the running job to stop at its next step boundary (what the handler does; the Python
/// package calls it when Python sees Ctrl-C).
pub fn request() {
    REQUESTED.store(true, Ordering::SeqCst);
}

/// Forgets an earlier request, before a new job in the same process.
pub fn clear() {
    REQUESTED.store(false, Ordering::SeqCst);
}

/// Whether a stop was asked for.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

/// A run stopped on request, with where it was saved.
#[derive(Debug)]
pub struct Interrupted {
    /// The run folder (to resume).
    pub run_dir: PathBuf,
    /// The step saved in `last.ckpt`, and the run's total.
    pub step: usize,
    pub total_steps: usize,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "interrupted at step {} of {}; {} holds that step. Continue with: train --resume {}",
            self.step,
            self.total_steps,
            self.run_dir.join("last.ckpt").display(),
            self.run_dir.display()
        )
    }
}

impl std::error::Error for Interrupted {}
