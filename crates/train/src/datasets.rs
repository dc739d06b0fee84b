//! The train / val / test splits a config names.

use superreg_data::PairDataset;
use superreg_data::demo::{DemoDataset, Split};

use crate::config::{Config, DatasetSection};

pub struct Splits {
    pub train: Box<dyn PairDataset>,
    pub val: Box<dyn PairDataset>,
    pub test: Box<dyn PairDataset>,
    /// Radius of the geometric overlap labels, where a dataset has no labels of its own.
    pub overlap_radius: f32,
}

pub fn splits(cfg: &Config) -> anyhow::Result<Splits> {
    match &cfg.dataset {
        None => anyhow::bail!("dataset: this command needs a [dataset] section in the config"),
        Some(DatasetSection::Demo {
            train_shapes,
            val_shapes,
            test_shapes,
            p_keep,
        }) => {
            let make = |split, n| Box::new(DemoDataset::new(split, n, cfg.seed, *p_keep)) as Box<dyn PairDataset>;
            Ok(Splits {
                train: make(Split::Train, *train_shapes),
                val: make(Split::Val, *val_shapes),
                test: make(Split::Test, *test_shapes),
                overlap_radius: 0.04,
            })
        }
    }
}
