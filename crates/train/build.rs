//! Records the git commit the binaries are built from, for checkpoint headers.

use std::process::Command;

fn main() {
    let commit = Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=SUPERREG_COMMIT={commit}");
    // A new commit moves HEAD's branch ref (or packed-refs); uncommitted edits are not seen.
    // Only paths that exist: cargo counts a missing one as changed, which reran this script
    // and rebuilt the crate on every build.
    for f in ["../../.git/HEAD", "../../.git/refs/heads", "../../.git/packed-refs"] {
        if std::path::Path::new(f).exists() {
            println!("cargo:rerun-if-changed={f}");
        }
    }
}
