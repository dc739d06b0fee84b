//! The `[dataset]` section: which benchmark, where its files are, and its protocol values.
//! Relative paths are taken from the working directory.

use std::path::PathBuf;

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

/// The dataset, by kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DatasetSection {
    /// The embedded procedural shapes under the ModelNet protocol (no download).
    Demo {
        train_shapes: usize,
        val_shapes: usize,
        test_shapes: usize,
        /// Fraction of each cloud kept by the half-space crop (0.7 ModelNet, 0.5 ModelLoNet).
        #[serde(default = "p_keep")]
        p_keep: f64,
    },
    /// ModelNet40 (half1 for training and validation, half2 for testing).
    #[serde(rename = "modelnet")]
    ModelNet {
        /// The `modelnet40_ply_hdf5_2048` folder (`source = "h5"`) or the `ModelNet40` mesh
        /// folder (`source = "off"`).
        root: PathBuf,
        #[serde(default)]
        source: ModelNetSource,
        /// Crop keep ratio for training and validation.
        #[serde(default = "p_keep")]
        p_keep: f64,
        /// Crop keep ratio of the test split (0.5 is ModelLoNet); `p_keep` when left out.
        test_p_keep: Option<f64>,
        /// Where sampled meshes are cached (default `<root>/superreg-cache`).
        cache_dir: Option<PathBuf>,
    },
    /// 3DMatch / 3DLoMatch: training and validation from the preprocessed release's pair
    /// lists, testing on an official benchmark's `gt.log` pairs.
    #[serde(rename = "3dmatch")]
    ThreeDMatch {
        /// The folder holding `train/`, `test/`, `metadata/` and `benchmarks/`.
        root: PathBuf,
        #[serde(default = "train_list")]
        train_list: PathBuf,
        #[serde(default = "val_list")]
        val_list: PathBuf,
        /// `3DMatch` or `3DLoMatch` (a folder under `<root>/benchmarks`).
        #[serde(default = "benchmark")]
        benchmark: String,
        /// `pth` (the preprocessed release, `test/<scene>/cloud_bin_k.pth`) or `ply` (the
        /// original benchmark, `<fragments_dir>/<scene>/cloud_bin_k.ply`) for the test pairs.
        #[serde(default)]
        fragments: FragmentFormat,
        fragments_dir: Option<PathBuf>,
        /// Radius of the ground-truth overlap masks (m).
        #[serde(default = "threedmatch_overlap")]
        overlap_radius: f64,
        /// Where overlap masks are cached (default `<root>/superreg-cache`).
        cache_dir: Option<PathBuf>,
    },
    /// KITTI odometry: drives 0-5 train, 6-7 validation, 8-10 test.
    Kitti {
        /// The folder holding `dataset/sequences` and `dataset/poses`.
        root: PathBuf,
        /// Radius of the geometric overlap labels on the voxelized scans (m).
        #[serde(default = "kitti_overlap")]
        overlap_radius: f64,
        /// Where ICP-refined poses are cached (default `<root>/icp`, Predator's layout).
        icp_cache: Option<PathBuf>,
    },
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelNetSource {
    #[default]
    H5,
    Off,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FragmentFormat {
    #[default]
    Pth,
    Ply,
}

fn p_keep() -> f64 {
    0.7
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
fn threedmatch_overlap() -> f64 {
    0.0375
}
fn kitti_overlap() -> f64 {
    0.3
}

fn fraction(v: f64, key: &str) -> Result<()> {
    if !(v > 0.0 && v <= 1.0) {
        bail!("dataset.{key}: must be in (0, 1], got {v}");
    }
    Ok(())
}

fn radius(v: f64) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        bail!("dataset.overlap_radius: must be a positive number, got {v}");
    }
    Ok(())
}

impl DatasetSection {
    pub fn name(&self) -> &'static str {
        match self {
            DatasetSection::Demo { .. } => "demo",
            DatasetSection::ModelNet { .. } => "modelnet",
            DatasetSection::ThreeDMatch { .. } => "3dmatch",
            DatasetSection::Kitti { .. } => "kitti",
        }
    }

    pub fn validate(&self) -> Result<()> {
        match self {
            DatasetSection::Demo {
                train_shapes,
                val_shapes,
                test_shapes,
                p_keep,
            } => {
                for (v, k) in [
                    (train_shapes, "train_shapes"),
                    (val_shapes, "val_shapes"),
                    (test_shapes, "test_shapes"),
                ] {
                    if *v == 0 {
                        bail!("dataset.{k}: must be at least 1");
                    }
                }
                fraction(*p_keep, "p_keep")
            }
            DatasetSection::ModelNet {
                p_keep, test_p_keep, ..
            } => {
                fraction(*p_keep, "p_keep")?;
                test_p_keep.map_or(Ok(()), |p| fraction(p, "test_p_keep"))
            }
            DatasetSection::ThreeDMatch {
                benchmark,
                fragments,
                fragments_dir,
                overlap_radius,
                ..
            } => {
                if benchmark.is_empty() || benchmark.contains(['/', '\\']) {
                    bail!(
                        "dataset.benchmark: expected a benchmark folder name such as `3DMatch` or `3DLoMatch`, got `{benchmark}`"
                    );
                }
                if *fragments == FragmentFormat::Ply && fragments_dir.is_none() {
                    bail!(
                        "dataset.fragments_dir: needed with fragments = \"ply\" (the folder of <scene>/cloud_bin_k.ply)"
                    );
                }
                radius(*overlap_radius)
            }
            DatasetSection::Kitti { overlap_radius, .. } => radius(*overlap_radius),
        }
    }
}
