//! The train / val / test splits a config names.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use superreg_data::augment::{kitti_protocol, threedmatch_protocol};
use superreg_data::demo::DemoDataset;
use superreg_data::kitti::{self, KittiDataset};
use superreg_data::modelnet::{self, ModelNetDataset};
use superreg_data::threedmatch::{Fragments, ThreeDMatchDataset, benchmark_pairs, read_pairs};
use superreg_data::{PairDataset, Split};

use crate::config::{Config, DatasetSection, FragmentFormat, ModelNetSource};

pub struct Splits {
    pub train: Box<dyn PairDataset>,
    pub val: Box<dyn PairDataset>,
    pub test: Box<dyn PairDataset>,
    /// Radius of the geometric overlap labels, where a dataset has no labels of its own.
    pub overlap_radius: f32,
}

fn boxed(d: impl PairDataset + 'static) -> Box<dyn PairDataset> {
    Box::new(d)
}

fn cache_dir(root: &Path, given: &Option<PathBuf>) -> PathBuf {
    given.clone().unwrap_or_else(|| root.join("superreg-cache"))
}

pub fn splits(cfg: &Config) -> Result<Splits> {
    let Some(section) = &cfg.dataset else {
        anyhow::bail!("dataset: this command needs a [dataset] section in the config");
    };
    let name = section.name();
    let load = || -> Result<Splits> {
        Ok(match section {
            DatasetSection::Demo {
                train_shapes,
                val_shapes,
                test_shapes,
                p_keep,
            } => {
                let make = |split, n| boxed(DemoDataset::new(split, n, cfg.seed, *p_keep));
                Splits {
                    train: make(Split::Train, *train_shapes),
                    val: make(Split::Val, *val_shapes),
                    test: make(Split::Test, *test_shapes),
                    overlap_radius: 0.04,
                }
            }
            DatasetSection::ModelNet {
                root,
                source,
                p_keep,
                test_p_keep,
                cache_dir: cache,
            } => {
                let cache = cache_dir(root, cache).join("off-2048");
                let read = |split| match source {
                    ModelNetSource::H5 => modelnet::read_h5_release(root, split),
                    ModelNetSource::Off => modelnet::read_off_release(root, split, &cache),
                };
                Splits {
                    train: boxed(ModelNetDataset::new(read(Split::Train)?, *p_keep)),
                    val: boxed(ModelNetDataset::new(read(Split::Val)?, *p_keep)),
                    test: boxed(ModelNetDataset::new(read(Split::Test)?, test_p_keep.unwrap_or(*p_keep))),
                    overlap_radius: 0.04,
                }
            }
            DatasetSection::ThreeDMatch {
                root,
                train_list,
                val_list,
                benchmark,
                fragments,
                fragments_dir,
                overlap_radius,
                cache_dir: cache,
            } => {
                let cache = cache_dir(root, cache).join(format!("overlap-{overlap_radius}"));
                let radius = *overlap_radius as f32;
                let list = |rel: &Path, steps, tag: &str| -> Result<Box<dyn PairDataset>> {
                    Ok(boxed(ThreeDMatchDataset {
                        root: root.clone(),
                        pairs: read_pairs(&root.join(rel))?,
                        steps,
                        overlap_radius: radius,
                        cache: cache.join(tag),
                        voxel: None,
                    }))
                };
                let (fmt, frag_root, voxel) = match fragments {
                    FragmentFormat::Pth => (Fragments::Pth, root.clone(), None),
                    FragmentFormat::Ply => (
                        Fragments::Ply,
                        fragments_dir.clone().expect("validated"),
                        Some(cfg.preprocessing.first_subsampling_dl as f32),
                    ),
                };
                Splits {
                    train: list(train_list, threedmatch_protocol(), "train")?,
                    val: list(val_list, Vec::new(), "val")?,
                    test: boxed(ThreeDMatchDataset {
                        root: frag_root,
                        pairs: benchmark_pairs(&root.join("benchmarks").join(benchmark), fmt)?,
                        steps: Vec::new(),
                        overlap_radius: radius,
                        cache: cache.join(format!("{benchmark}-{fragments:?}")),
                        voxel,
                    }),
                    overlap_radius: radius,
                }
            }
            DatasetSection::Kitti {
                root,
                overlap_radius,
                icp_cache,
            } => {
                let icp_cache = icp_cache.clone().unwrap_or_else(|| root.join("icp"));
                let split = |drives: &[usize], steps| -> Result<Box<dyn PairDataset>> {
                    Ok(boxed(KittiDataset {
                        root: root.clone(),
                        pairs: kitti::list_pairs(root, drives)?,
                        steps,
                        icp_cache: icp_cache.clone(),
                    }))
                };
                Splits {
                    train: split(&kitti::TRAIN_DRIVES, kitti_protocol())?,
                    val: split(&kitti::VAL_DRIVES, Vec::new())?,
                    test: split(&kitti::TEST_DRIVES, Vec::new())?,
                    overlap_radius: *overlap_radius as f32,
                }
            }
        })
    };
    load().with_context(|| {
        format!("dataset ({name}): cannot read it (datasets/README.md tells where to get it and how to lay it out)")
    })
}
