//! Locating the shared sample data (`../shared/data` beside the project, or `$SUPERREG_DATA`)
//! for tests. Outside CI a missing folder skips the test with a message; with `CI=true` it is
//! a failure.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

pub fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("SUPERREG_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    if dir.join("README.md").is_file() {
        return Some(dir);
    }
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("CI=true but the shared sample data is missing at {}", dir.display());
    }
    eprintln!(
        "SKIP: shared sample data not found at {} (set SUPERREG_DATA)",
        dir.display()
    );
    None
}

/// A fresh empty temporary folder for one test.
/// The `[model]` section of the tests' tiny network (two levels, 8 -> 32 channels, d = 16).
#[allow(dead_code)]
pub const TINY_MODEL: &str = r#"[model]
architecture = ["simple", "resnetb_strided", "resnetb"]
first_feats_dim = 8
d_model = 16
heads = 2
d_ff = 32
transformer_layers = 1
"#;

pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("superreg-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The 3DMatch benchmark scene names.
pub const SCENES: [&str; 8] = [
    "7-scenes-redkitchen",
    "sun3d-home_at-home_at_scan1_2013_jan_1",
    "sun3d-home_md-home_md_scan9_2012_sep_30",
    "sun3d-hotel_uc-scan3",
    "sun3d-hotel_umd-maryland_hotel1",
    "sun3d-hotel_umd-maryland_hotel3",
    "sun3d-mit_76_studyroom-76-1studyroom2",
    "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika",
];
