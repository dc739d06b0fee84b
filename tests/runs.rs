//! Reading a run folder in the train crate's tests (kept out of `common`, which the geometry
//! and data crates' tests share and which has no JSON).

use std::path::Path;

/// The lines of a run folder's `metrics.jsonl`.
pub fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}
