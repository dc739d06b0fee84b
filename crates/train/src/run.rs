//! The run folder and the rules that keep it: a new run never writes over an existing one
//! unless told to (`--overwrite`), and a resumed run is checked against its checkpoint before
//! anything in the folder is touched, so a refused command leaves the run as it was.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};

use crate::checkpoint;
use crate::config::Config;

/// Files of a run folder.
#[derive(Debug, Clone)]
pub struct RunPaths {
    pub dir: PathBuf,
}

impl RunPaths {
    pub fn new(dir: &Path) -> RunPaths {
        RunPaths { dir: dir.to_path_buf() }
    }
    pub fn last(&self) -> PathBuf {
        self.dir.join("last.ckpt")
    }
    pub fn best(&self) -> PathBuf {
        self.dir.join("best.ckpt")
    }
    pub fn metrics(&self) -> PathBuf {
        self.dir.join("metrics.jsonl")
    }
    pub fn config(&self) -> PathBuf {
        self.dir.join("config.toml")
    }
    pub fn summary(&self) -> PathBuf {
        self.dir.join("summary.json")
    }

    /// The files a run writes, those of them present.
    pub fn present(&self) -> Vec<PathBuf> {
        [self.config(), self.metrics(), self.last(), self.best(), self.summary()]
            .into_iter()
            .filter(|p| p.exists())
            .collect()
    }
}

fn names(files: &[PathBuf]) -> String {
    files
        .iter()
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Makes `dir` ready for a new run: refused when it holds a run, unless `overwrite`, in which
/// case the run's files (only those) are removed first.
pub fn claim_new(dir: &Path, overwrite: bool) -> Result<()> {
    let paths = RunPaths::new(dir);
    if dir.exists() && !dir.is_dir() {
        bail!("--out {}: exists and is not a folder", dir.display());
    }
    let present = paths.present();
    if present.is_empty() {
        return Ok(());
    }
    if !overwrite {
        bail!(
            "{}: already holds a run ({}); continue it with `train --resume {}`, start it over with --overwrite, or choose another folder with --out",
            dir.display(),
            names(&present),
            dir.display()
        );
    }
    tracing::warn!(
        "--overwrite: removing the run in {} ({})",
        dir.display(),
        names(&present)
    );
    for p in present {
        std::fs::remove_file(&p).map_err(|e| anyhow::anyhow!("{}: cannot remove: {e}", p.display()))?;
    }
    Ok(())
}

/// The config of the run in `dir` to resume: `given` (a config file) or the run's own
/// `config.toml`, with `sets` applied; refused before anything is written when the folder is
/// not a run or when any key that shapes training differs from the checkpoint's (all of them
/// are named).
pub fn resume_config(dir: &Path, given: Option<&Path>, sets: &[String]) -> Result<Config> {
    let paths = RunPaths::new(dir);
    if !dir.is_dir() {
        bail!("--resume {}: no such run folder", dir.display());
    }
    if !paths.last().is_file() {
        bail!(
            "--resume {}: no last.ckpt there (not a run folder, or a run stopped before its first checkpoint); start a new run with `train CONFIG --out {}`",
            dir.display(),
            dir.display()
        );
    }
    let cfg = match given {
        Some(p) => Config::load_with(p, sets)?,
        None => Config::load_with(&paths.config(), sets)?,
    };
    let (_, theirs, _) = checkpoint::read_header(&paths.last())?;
    // "auto" values compared as the run resolved them, so the config a run was started with
    // resumes it.
    let cfg = cfg.resolved_as(&theirs);
    let diffs = cfg.trajectory_mismatches(&theirs);
    if !diffs.is_empty() {
        bail!(
            "--resume {}: the config differs from the run's checkpoint in {} setting{} that change{} training (resume with the run's own config, or start a new run):\n  {}",
            dir.display(),
            diffs.len(),
            if diffs.len() == 1 { "" } else { "s" },
            if diffs.len() == 1 { "s" } else { "" },
            diffs.join("\n  ")
        );
    }
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_run_refuses_an_existing_one_and_overwrite_removes_only_its_files() {
        let dir = std::env::temp_dir().join(format!("superreg-claim-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        claim_new(&dir, false).unwrap();
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("notes.txt"), "mine").unwrap();
        claim_new(&dir, false).unwrap();
        std::fs::write(dir.join("metrics.jsonl"), "{}\n").unwrap();
        std::fs::write(dir.join("last.ckpt"), "x").unwrap();
        let e = claim_new(&dir, false).unwrap_err().to_string();
        assert!(
            e.contains("metrics.jsonl, last.ckpt") && e.contains("--resume") && e.contains("--overwrite"),
            "{e}"
        );
        claim_new(&dir, true).unwrap();
        assert!(!dir.join("last.ckpt").exists() && !dir.join("metrics.jsonl").exists());
        assert!(dir.join("notes.txt").exists(), "other files stay");
        let e = resume_config(&dir.join("missing"), None, &[]).unwrap_err().to_string();
        assert!(e.contains("no such run folder"), "{e}");
        let e = resume_config(&dir, None, &[]).unwrap_err().to_string();
        assert!(e.contains("no last.ckpt"), "{e}");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "nothing written");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
