//! 3DMatch / 3DLoMatch: training and validation from the preprocessed release's pair lists,
//! testing on an official benchmark's `gt.log` pairs. The test split is reported with the
//! benchmark's own protocol (`est.log` files scored against `gt.log` / `gt.info`, the same code
//! as the model-free `eval --protocol 3dmatch`) plus IR and FMR; other splits, whose pairs are
//! not the benchmark's, with IR and FMR only.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use superreg_data::PairDataset;
use superreg_data::augment::threedmatch_protocol;
use superreg_data::threedmatch::{Fragments, ThreeDMatchDataset, benchmark_pairs, read_pairs};
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::io::threedmatch::{LogEntry, format_log};
use superreg_geometry::metrics::correspondence::{FMR_THRESHOLD, mean_match_stats, scene_match_stats};
use superreg_geometry::transform::Rigid;

use super::{Benchmark, ReportInput, SplitContext, Splits, boxed, cache_dir, radius};
use crate::threedmatch_protocol::{Report, evaluate_3dmatch, render};

/// `kind = "3dmatch"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThreeDMatchSection {
    /// The folder holding `train/`, `test/`, `metadata/` and `benchmarks/`.
    pub root: PathBuf,
    #[serde(default = "train_list")]
    pub train_list: PathBuf,
    #[serde(default = "val_list")]
    pub val_list: PathBuf,
    /// `3DMatch` or `3DLoMatch` (a folder under `<root>/benchmarks`).
    #[serde(default = "benchmark")]
    pub benchmark: String,
    /// `pth` (the preprocessed release, `test/<scene>/cloud_bin_k.pth`) or `ply` (the original
    /// benchmark, `<fragments_dir>/<scene>/cloud_bin_k.ply`) for the test pairs.
    #[serde(default)]
    pub fragments: FragmentFormat,
    pub fragments_dir: Option<PathBuf>,
    /// Radius of the ground-truth overlap masks (m).
    #[serde(default = "overlap")]
    pub overlap_radius: f64,
    /// Where overlap masks are cached (default `<root>/superreg-cache`).
    pub cache_dir: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FragmentFormat {
    #[default]
    Pth,
    Ply,
}

impl FragmentFormat {
    fn reader(self) -> Fragments {
        match self {
            FragmentFormat::Pth => Fragments::Pth,
            FragmentFormat::Ply => Fragments::Ply,
        }
    }
}

fn train_list() -> PathBuf {
    "metadata/train_info.pkl".into()
}
fn val_list() -> PathBuf {
    "metadata/val_info.pkl".into()
}
fn benchmark() -> String {
    "3DMatch".into()
}
fn overlap() -> f64 {
    0.0375
}

impl ThreeDMatchSection {
    fn benchmark_dir(&self) -> PathBuf {
        self.root.join("benchmarks").join(&self.benchmark)
    }
}

impl Benchmark for ThreeDMatchSection {
    fn name(&self) -> &'static str {
        "3dmatch"
    }

    fn validate(&self) -> Result<()> {
        let b = &self.benchmark;
        if b.is_empty() || b.contains(['/', '\\']) {
            bail!("dataset.benchmark: expected a benchmark folder name such as `3DMatch` or `3DLoMatch`, got `{b}`");
        }
        if self.fragments == FragmentFormat::Ply && self.fragments_dir.is_none() {
            bail!("dataset.fragments_dir: needed with fragments = \"ply\" (the folder of <scene>/cloud_bin_k.ply)");
        }
        radius(self.overlap_radius)
    }

    fn splits(&self, ctx: SplitContext) -> Result<Splits> {
        let r = self.overlap_radius;
        let cache = cache_dir(&self.root, &self.cache_dir).join(format!("overlap-{r}"));
        let radius = r as f32;
        let list = |rel: &Path, steps, tag: &str| -> Result<Box<dyn PairDataset>> {
            Ok(boxed(ThreeDMatchDataset {
                root: self.root.clone(),
                pairs: read_pairs(&self.root.join(rel))?,
                steps,
                overlap_radius: radius,
                cache: cache.join(tag),
                voxel: None,
            }))
        };
        let (frag_root, voxel) = match self.fragments {
            FragmentFormat::Pth => (self.root.clone(), None),
            FragmentFormat::Ply => (
                self.fragments_dir.clone().expect("validated"),
                ctx.first_subsampling_dl.map(|v| v as f32),
            ),
        };
        Ok(Splits {
            train: list(&self.train_list, threedmatch_protocol(), "train")?,
            val: list(&self.val_list, Vec::new(), "val")?,
            test: boxed(ThreeDMatchDataset {
                root: frag_root,
                pairs: benchmark_pairs(&self.benchmark_dir(), self.fragments.reader())?,
                steps: Vec::new(),
                overlap_radius: radius,
                cache: cache.join(format!("{}-{:?}", self.benchmark, self.fragments)),
                voxel,
            }),
            overlap_radius: radius,
            cube_search: false,
        })
    }

    fn report(&self, input: &ReportInput) -> Result<(Value, String)> {
        if input.test_split {
            return self.benchmark_report(input);
        }
        let ratios: Vec<f64> = input.records.iter().map(|r| r.inlier_ratio).collect();
        let m = scene_match_stats(&ratios, FMR_THRESHOLD);
        let line = format!(
            "3DMatch split pairs: IR {:.1} %  FMR {:.1} % (registration recall is the benchmark's protocol: --split test)\n",
            100.0 * m.inlier_ratio,
            100.0 * m.feature_matching_recall
        );
        let j = json!({"protocol": "3dmatch-split", "pairs": input.records.len(), "ir": m.inlier_ratio, "fmr": m.feature_matching_recall});
        Ok((j, line))
    }
}

/// The scene and fragment number of a fragment path (`.../<scene>/cloud_bin_<k>.<ext>`).
fn fragment_id(path: &str) -> Option<(String, usize)> {
    let p = Path::new(path);
    let scene = p.parent()?.file_name()?.to_string_lossy().into_owned();
    let k = p
        .file_stem()?
        .to_string_lossy()
        .strip_prefix("cloud_bin_")?
        .parse()
        .ok()?;
    Some((scene, k))
}

impl ThreeDMatchSection {
    /// Writes `<out>/est/<scene>/est.log` (the benchmark's own format: fragment `j` into `i`)
    /// and scores them with the benchmark protocol; adds per-scene IR and FMR.
    fn benchmark_report(&self, input: &ReportInput) -> Result<(Value, String)> {
        let bench = self.benchmark_dir();
        let pairs = benchmark_pairs(&bench, self.fragments.reader())?;
        let mut scenes: Vec<(String, Vec<LogEntry>, Vec<f64>)> = Vec::new();
        for r in input.records {
            let p = &pairs[r.index];
            let (Some((scene, j)), Some((_, i))) = (fragment_id(&p.src), fragment_id(&p.tgt)) else {
                bail!(
                    "{}: pair {} has fragment paths without a scene and number",
                    bench.display(),
                    r.index
                );
            };
            if scenes.last().is_none_or(|s| s.0 != scene) {
                scenes.push((scene.clone(), Vec::new(), Vec::new()));
            }
            let s = scenes.last_mut().expect("pushed");
            s.1.push(LogEntry {
                i,
                j,
                n_frames: 0,
                pose: Rigid::from_rows4(&r.est),
            });
            s.2.push(r.inlier_ratio);
        }
        let est_dir = input.out.join("est");
        for (scene, log, _) in &scenes {
            write_atomic(&est_dir.join(scene).join("est.log"), format_log(log).as_bytes())?;
        }
        let report = Report::from(&evaluate_3dmatch(&bench, &est_dir)?);
        let stats: Vec<_> = scenes.iter().map(|s| scene_match_stats(&s.2, FMR_THRESHOLD)).collect();
        let mean = mean_match_stats(&stats);
        let per_scene: Vec<Value> = scenes
            .iter()
            .zip(&stats)
            .map(|(s, m)| json!({"scene": s.0, "ir": m.inlier_ratio, "fmr": m.feature_matching_recall}))
            .collect();
        let table = render(&report)
            + &format!(
                "IR {:.1} %  FMR {:.1} %\n",
                100.0 * mean.inlier_ratio,
                100.0 * mean.feature_matching_recall
            );
        let json = json!({
            "protocol": "3dmatch", "benchmark": self.benchmark, "recall": report,
            "ir": mean.inlier_ratio, "fmr": mean.feature_matching_recall, "match_scenes": per_scene,
            "est_dir": est_dir.display().to_string(),
        });
        Ok((json, table))
    }
}
