//! ModelNet40 and ModelLoNet (method-notes §3): clean 2,048-point shapes, from the
//! `modelnet40_ply_hdf5_2048` release or sampled from the original `.off` meshes (cached), put
//! through the RPMNet crop protocol. Training and validation use the first 20 categories
//! (half1: train and test splits), testing the other 20 (half2, test split).

use std::path::{Path, PathBuf};

use superreg_geometry::io::npy::{self, Dtype};
use superreg_geometry::io::{atomic::write_atomic, off, read_bytes};
use superreg_geometry::mesh::sample_surface;
use superreg_geometry::{Error, ParseError};

use crate::augment::{Augment, Working, modelnet_protocol};
use crate::sample::{PairDataset, PairSample, item};

/// The 40 categories in `shape_names.txt` order; half1 is the first 20, half2 the rest.
pub const CATEGORIES: [&str; 40] = [
    "airplane",
    "bathtub",
    "bed",
    "bench",
    "bookshelf",
    "bottle",
    "bowl",
    "car",
    "chair",
    "cone",
    "cup",
    "curtain",
    "desk",
    "door",
    "dresser",
    "flower_pot",
    "glass_box",
    "guitar",
    "keyboard",
    "lamp",
    "laptop",
    "mantel",
    "monitor",
    "night_stand",
    "person",
    "piano",
    "plant",
    "radio",
    "range_hood",
    "sink",
    "sofa",
    "stairs",
    "stool",
    "table",
    "tent",
    "toilet",
    "tv_stand",
    "vase",
    "wardrobe",
    "xbox",
];

/// Points per clean shape (the HDF5 release's count; OFF meshes are sampled to it).
pub const POINTS: usize = 2048;

pub use crate::sample::Split;

/// The categories of a split: half1 for training and validation, half2 for testing.
fn half(split: Split) -> &'static [&'static str] {
    match split {
        Split::Train | Split::Val => &CATEGORIES[..20],
        Split::Test => &CATEGORIES[20..],
    }
}

/// The file split a split reads: validation is half1's test files.
fn file_split(split: Split) -> &'static str {
    match split {
        Split::Train => "train",
        Split::Val | Split::Test => "test",
    }
}

/// One clean shape.
#[derive(Debug, Clone, PartialEq)]
pub struct Shape {
    pub points: Vec<[f32; 3]>,
    pub category: String,
}

fn h5_error(path: &Path, what: &str, e: impl std::fmt::Display) -> Error {
    ParseError::field(what, e.to_string()).in_file(path)
}

/// The shapes of one `ply_data_*.h5` file: `data` (S, 2048, 3) and `label` (S, 1) indexing
/// `names`.
pub fn read_h5(path: &Path, names: &[String]) -> Result<Vec<Shape>, Error> {
    let file = hdf5_pure::File::from_bytes(read_bytes(path)?).map_err(|e| h5_error(path, "file", e))?;
    let data = file.dataset("data").map_err(|e| h5_error(path, "data", e))?;
    let shape = data.shape().map_err(|e| h5_error(path, "data", e))?;
    let [s, n, 3] = shape[..] else {
        return Err(ParseError::field("data", format!("shape {shape:?}, expected (shapes, points, 3)")).in_file(path));
    };
    let values = data.read_f32().map_err(|e| h5_error(path, "data", e))?;
    let labels = file
        .dataset("label")
        .and_then(|d| d.read_i64())
        .map_err(|e| h5_error(path, "label", e))?;
    if labels.len() != s as usize {
        return Err(ParseError::field("label", format!("{} labels for {s} shapes", labels.len())).in_file(path));
    }
    let n = n as usize;
    labels
        .iter()
        .enumerate()
        .map(|(k, &l)| {
            let category = usize::try_from(l)
                .ok()
                .and_then(|l| names.get(l))
                .ok_or_else(|| {
                    ParseError::field(
                        "label",
                        format!("shape {k} has label {l}, but there are {} categories", names.len()),
                    )
                    .in_file(path)
                })?
                .clone();
            let points = values[k * n * 3..(k + 1) * n * 3]
                .chunks_exact(3)
                .map(|p| [p[0], p[1], p[2]])
                .collect();
            Ok(Shape { points, category })
        })
        .collect()
}

fn text_lines(path: &Path) -> Result<Vec<String>, Error> {
    let bytes = read_bytes(path)?;
    let text = String::from_utf8(bytes).map_err(|_| ParseError::whole("not UTF-8 text").in_file(path))?;
    Ok(text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect())
}

/// The shapes of `split` from the HDF5 release folder (`shape_names.txt`, `train_files.txt` /
/// `test_files.txt` listing the `.h5` files; listed paths are resolved by file name in `dir`).
pub fn read_h5_release(dir: &Path, split: Split) -> Result<Vec<Shape>, Error> {
    let names = text_lines(&dir.join("shape_names.txt"))?;
    let list = dir.join(format!("{}_files.txt", file_split(split)));
    let mut shapes = Vec::new();
    for entry in text_lines(&list)? {
        let name = Path::new(&entry)
            .file_name()
            .ok_or_else(|| ParseError::whole(format!("`{entry}` names no file")).in_file(&list))?;
        shapes.extend(read_h5(&dir.join(name), &names)?);
    }
    let half = half(split);
    shapes.retain(|s| half.contains(&s.category.as_str()));
    if shapes.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no shapes of the {:?} categories in the {} files",
            dir.display(),
            split,
            file_split(split)
        )));
    }
    Ok(shapes)
}

/// Centres a cloud and scales it into the unit sphere (how the HDF5 release is normalised).
pub fn normalise(points: &mut [[f32; 3]]) {
    let n = points.len().max(1) as f64;
    let c: [f64; 3] = std::array::from_fn(|k| points.iter().map(|p| p[k] as f64).sum::<f64>() / n);
    let r = points
        .iter()
        .map(|p| (0..3).map(|k| (p[k] as f64 - c[k]).powi(2)).sum::<f64>().sqrt())
        .fold(0.0, f64::max);
    let s = if r > 0.0 { 1.0 / r } else { 1.0 };
    for p in points {
        *p = std::array::from_fn(|k| ((p[k] as f64 - c[k]) * s) as f32);
    }
}

/// One OFF mesh sampled to [`POINTS`] points by area, normalised, cached as an `(N, 6)` `.npy`
/// (points and normals) under `cache`. The sampling seed is a hash of the mesh's file name, so
/// the cache can always be rebuilt identically.
pub fn sampled_off(path: &Path, cache: &Path) -> Result<Vec<[f32; 3]>, Error> {
    if let Ok(bytes) = std::fs::read(cache) {
        if let Ok(a) = npy::parse_array(&bytes)
            && a.shape == [POINTS, 6]
        {
            return Ok(a.to_points().expect("(N, 6) array"));
        }
        tracing::warn!("{}: unreadable cache entry, sampling the mesh again", cache.display());
    }
    let mesh = off::parse(&read_bytes(path)?).map_err(|e| e.in_file(path))?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let seed = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    let mut cloud =
        sample_surface(&mesh, POINTS, seed).map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))?;
    normalise(&mut cloud.points);
    let normals = cloud.normals.unwrap_or_else(|| vec![[0.0; 3]; POINTS]);
    let data: Vec<f64> = cloud
        .points
        .iter()
        .zip(&normals)
        .flat_map(|(p, n)| p.iter().chain(n).map(|&v| v as f64).collect::<Vec<_>>())
        .collect();
    write_atomic(cache, &npy::to_bytes(&[POINTS, 6], &data, Dtype::F32))?;
    Ok(cloud.points)
}

/// The shapes of `split` from the original mesh folder (`<category>/<train|test>/*.off`), in
/// category order then file-name order.
pub fn read_off_release(dir: &Path, split: Split, cache: &Path) -> Result<Vec<Shape>, Error> {
    let mut shapes = Vec::new();
    for &category in half(split) {
        let folder = dir.join(category).join(file_split(split));
        if !folder.is_dir() {
            continue;
        }
        let mut files: Vec<PathBuf> = std::fs::read_dir(&folder)
            .map_err(|e| Error::io(&folder, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("off")))
            .collect();
        files.sort();
        for f in files {
            let stem = f.file_stem().unwrap_or_default().to_string_lossy().into_owned();
            let entry = cache.join(category).join(file_split(split)).join(format!("{stem}.npy"));
            shapes.push(Shape {
                points: sampled_off(&f, &entry)?,
                category: category.to_string(),
            });
        }
    }
    if shapes.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no .off meshes of the {:?} categories (expected <category>/{}/*.off)",
            dir.display(),
            split,
            file_split(split)
        )));
    }
    Ok(shapes)
}

/// A ModelNet split under the crop protocol. Pairs are pure functions of `(index, seed)`.
#[derive(Debug, Clone)]
pub struct ModelNetDataset {
    pub shapes: Vec<Shape>,
    pub steps: Vec<Augment>,
}

impl ModelNetDataset {
    pub fn new(shapes: Vec<Shape>, p_keep: f64) -> ModelNetDataset {
        ModelNetDataset {
            shapes,
            steps: modelnet_protocol(p_keep),
        }
    }
}

impl PairDataset for ModelNetDataset {
    fn len(&self) -> usize {
        self.shapes.len()
    }

    fn get(&self, index: usize, seed: u64) -> Result<PairSample, String> {
        let shape = item(&self.shapes, index, "ModelNet")?;
        let w = Working::from_clean(&shape.points).run(&self.steps, seed);
        Ok(w.into_sample(Some(shape.points.clone())))
    }
}
