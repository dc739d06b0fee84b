//! Reading a run folder in the train crate's tests (kept out of `common`, which the geometry
//! and data crates' tests share and which has no JSON).

use std::path::Path;

/// The lines of a run folder's `metrics.jsonl`, without the steps' wall times (`seconds`,
/// which no two runs share; each step line must have one, positive).
pub fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            if v.get("loss").is_some() {
                let seconds = v.as_object_mut().unwrap().remove("seconds");
                assert!(
                    seconds.as_ref().and_then(|s| s.as_f64()).is_some_and(|s| s > 0.0),
                    "a step line without its time: {l}"
                );
            }
            v
        })
        .collect()
}
