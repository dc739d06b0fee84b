//! Model-free evaluation of registration estimates against a benchmark's ground truth
//! (`eval --protocol 3dmatch`): reads `<estimates>/<scene>/est.log` for every scene.

use std::path::Path;

use anyhow::{Result, bail};
use serde::Serialize;
use superreg_geometry::io::threedmatch::{LogEntry, read_benchmark, read_log};
use superreg_geometry::metrics::threedmatch::{RecallSummary, registration_recall};

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SceneRow {
    pub name: String,
    pub pairs: usize,
    /// Registration recall as a fraction in [0, 1].
    pub rr: f64,
    /// Median RRE (degrees) and RTE (metres) over successful pairs; null when none.
    pub rre: Option<f64>,
    pub rte: Option<f64>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct MeanRow {
    pub rr: f64,
    pub rre: Option<f64>,
    pub rte: Option<f64>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    pub scenes: Vec<SceneRow>,
    pub mean: MeanRow,
}

impl From<&RecallSummary> for Report {
    fn from(s: &RecallSummary) -> Self {
        Report {
            scenes: s
                .scenes
                .iter()
                .map(|r| SceneRow {
                    name: r.name.clone(),
                    pairs: r.pairs,
                    rr: r.recall,
                    rre: r.rre_deg,
                    rte: r.rte_m,
                })
                .collect(),
            mean: MeanRow {
                rr: s.recall,
                rre: s.rre_deg,
                rte: s.rte_m,
            },
        }
    }
}

/// Evaluates the estimates folder against the benchmark folder.
pub fn evaluate_3dmatch(benchmark: &Path, estimates: &Path) -> Result<RecallSummary> {
    if !estimates.is_dir() {
        bail!("--estimates {}: no such folder", estimates.display());
    }
    let scenes = read_benchmark(benchmark)?;
    if !scenes.iter().any(|s| estimates.join(&s.name).join("est.log").is_file()) {
        bail!(
            "--estimates {}: none of the benchmark's {} scenes has an est.log there (expected <scene>/est.log, e.g. {})",
            estimates.display(),
            scenes.len(),
            scenes.first().map_or("?".into(), |s| format!("{}/est.log", s.name))
        );
    }
    let mut est: Vec<Vec<LogEntry>> = Vec::with_capacity(scenes.len());
    for s in &scenes {
        let path = estimates.join(&s.name).join("est.log");
        if path.is_file() {
            est.push(read_log(&path)?);
        } else {
            tracing::warn!(
                "{}: missing; all pairs of scene {} count as failures",
                path.display(),
                s.name
            );
            est.push(Vec::new());
        }
    }
    Ok(registration_recall(&scenes, &est))
}

/// The table printed on screen.
pub fn render(report: &Report) -> String {
    let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.3}"));
    let width = report.scenes.iter().map(|s| s.name.len()).max().unwrap_or(5).max(5);
    let mut out = format!(
        "{:<width$}  {:>6}  {:>7}  {:>9}  {:>7}\n",
        "scene", "pairs", "RR (%)", "RRE (deg)", "RTE (m)"
    );
    for s in &report.scenes {
        out += &format!(
            "{:<width$}  {:>6}  {:>7.2}  {:>9}  {:>7}\n",
            s.name,
            s.pairs,
            100.0 * s.rr,
            opt(s.rre),
            opt(s.rte)
        );
    }
    let pairs: usize = report.scenes.iter().map(|s| s.pairs).sum();
    out += &format!(
        "{:<width$}  {:>6}  {:>7.2}  {:>9}  {:>7}\n",
        "mean",
        pairs,
        100.0 * report.mean.rr,
        opt(report.mean.rre),
        opt(report.mean.rte)
    );
    out
}
