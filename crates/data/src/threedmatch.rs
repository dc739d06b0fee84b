//! The pair lists of the widely used preprocessed 3DMatch release (`train_info.pkl`,
//! `val_info.pkl`, `test_3DMatch_info.pkl`, `test_3DLoMatch_info.pkl`): a pickled dict of
//! parallel lists `src`, `tgt` (relative fragment paths), `rot` (3x3), `trans` (3x1) and
//! `overlap`. The pose maps the source fragment into the target fragment. Also the pairs of
//! the official benchmarks (`gt.log`, fragment `j` into `i`), over either the preprocessed
//! `.pth` fragments or the original `.ply` ones, and the dataset that serves them with
//! ground-truth overlap masks cached on disk.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::io::pickle::{self, Value};
use superreg_geometry::io::threedmatch::read_benchmark;
use superreg_geometry::io::{read_bytes, read_cloud};
use superreg_geometry::overlap::overlap_masks;
use superreg_geometry::voxel::voxel_subsample;
use superreg_geometry::{Error, ParseError, Rigid};

use crate::augment::{Augment, Working};
use crate::sample::{PairDataset, PairSample, item};

#[derive(Debug, Clone, PartialEq)]
pub struct MetaPair {
    /// Fragment path relative to the dataset root, e.g. `test/7-scenes-redkitchen/cloud_bin_1.pth`.
    pub src: String,
    pub tgt: String,
    /// Maps `src` into `tgt`.
    pub pose: Rigid,
    pub overlap: f64,
}

fn list<'a>(root: &'a Value, key: &str) -> Result<&'a [Value], ParseError> {
    root.get(key)
        .ok_or_else(|| ParseError::field(key, "missing from the pair list"))?
        .as_seq()
        .ok_or_else(|| ParseError::field(key, "is not a list"))
}

/// The `n` items of `key`, `per` numbers each: either a list of numpy arrays (or numbers)
/// or one stacked array whose first dimension is `n` (both layouts occur in the release).
fn items(root: &Value, key: &str, n: usize, per: usize) -> Result<Vec<Vec<f64>>, ParseError> {
    let v = root
        .get(key)
        .ok_or_else(|| ParseError::field(key, "missing from the pair list"))?;
    if let Some(a) = v.as_array() {
        if a.shape.first() != Some(&n) || a.data.len() != n * per {
            return Err(ParseError::field(
                key,
                format!("array of shape {:?}, expected {n} items of {per} numbers", a.shape),
            ));
        }
        return Ok(a.data.chunks(per).map(<[f64]>::to_vec).collect());
    }
    let l = v
        .as_seq()
        .ok_or_else(|| ParseError::field(key, format!("is a {}, expected a list or an array", v.kind())))?;
    if l.len() != n {
        return Err(ParseError::field(
            key,
            format!("has {} items but `src` has {n}", l.len()),
        ));
    }
    l.iter()
        .enumerate()
        .map(|(k, x)| match (x.as_array(), x.as_f64()) {
            (Some(a), _) if a.data.len() == per => Ok(a.data.clone()),
            (None, Some(f)) if per == 1 => Ok(vec![f]),
            _ => Err(ParseError::field(
                key,
                format!("item {k} is a {}, expected {per} numbers", x.kind()),
            )),
        })
        .collect()
}

/// Parses a pickled pair list.
pub fn parse_pairs(bytes: &[u8]) -> Result<Vec<MetaPair>, ParseError> {
    let root = pickle::parse(bytes)?;
    if !matches!(root, Value::Dict(_)) {
        return Err(ParseError::whole(format!(
            "expected a dict of lists, found a {}",
            root.kind()
        )));
    }
    let src = list(&root, "src")?;
    let tgt = list(&root, "tgt")?;
    let n = src.len();
    if tgt.len() != n {
        return Err(ParseError::field(
            "tgt",
            format!("has {} items but `src` has {n}", tgt.len()),
        ));
    }
    let rot = items(&root, "rot", n, 9)?;
    let trans = items(&root, "trans", n, 3)?;
    let overlap = items(&root, "overlap", n, 1)?;
    (0..n)
        .map(|k| {
            let path = |l: &[Value], key: &str| {
                l[k].as_str().map(str::to_string).ok_or_else(|| {
                    ParseError::field(key, format!("item {k} is a {}, expected a path string", l[k].kind()))
                })
            };
            Ok(MetaPair {
                src: path(src, "src")?,
                tgt: path(tgt, "tgt")?,
                pose: Rigid::new(Matrix3::from_row_slice(&rot[k]), Vector3::from_column_slice(&trans[k])),
                overlap: overlap[k][0],
            })
        })
        .collect()
}

/// Reads a pickled pair list, naming the file in errors.
pub fn read_pairs(path: &Path) -> Result<Vec<MetaPair>, Error> {
    let bytes = read_bytes(path)?;
    parse_pairs(&bytes).map_err(|e| e.in_file(path))
}

/// How benchmark fragments are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fragments {
    /// The preprocessed release: `test/<scene>/cloud_bin_<k>.pth` under the dataset root.
    Pth,
    /// The original benchmark: `<scene>/cloud_bin_<k>.ply` under the fragments folder.
    Ply,
}

/// The pairs of an official benchmark folder (`<scene>/gt.log`), each fragment `j` into
/// fragment `i`, in scene then log order; overlaps from `gt_overlap.log` where present
/// (otherwise NaN).
pub fn benchmark_pairs(dir: &Path, fragments: Fragments) -> Result<Vec<MetaPair>, Error> {
    let mut out = Vec::new();
    for scene in read_benchmark(dir)? {
        let path = |k: usize| match fragments {
            Fragments::Pth => format!("test/{}/cloud_bin_{k}.pth", scene.name),
            Fragments::Ply => format!("{}/cloud_bin_{k}.ply", scene.name),
        };
        for e in &scene.gt {
            let overlap = scene
                .overlap
                .as_ref()
                .and_then(|o| o.iter().find(|x| x.i == e.i && x.j == e.j))
                .map_or(f64::NAN, |x| x.overlap);
            out.push(MetaPair {
                src: path(e.j),
                tgt: path(e.i),
                pose: e.pose,
                overlap,
            });
        }
    }
    Ok(out)
}

/// Ground-truth overlap masks of a pair (a point overlaps when the other cloud has a point
/// within the radius under the pose), cached as `SRMASK1\n`, the two lengths (u32 LE) and the
/// bits of the source then the target mask. An entry whose lengths do not match the clouds is
/// recomputed.
pub fn cached_masks(
    cache: &Path,
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    pose: &Rigid,
    radius: f32,
) -> Result<(Vec<bool>, Vec<bool>), Error> {
    const MAGIC: &[u8] = b"SRMASK1\n";
    if let Ok(b) = std::fs::read(cache) {
        let len = |o: usize| {
            b.get(o..o + 4)
                .map(|x| u32::from_le_bytes(x.try_into().expect("4 bytes")) as usize)
        };
        if b.starts_with(MAGIC) && len(8) == Some(src.len()) && len(12) == Some(tgt.len()) {
            let bits = &b[16..];
            let bit = |i: usize| bits.get(i / 8).map(|x| x >> (i % 8) & 1 == 1);
            let all: Option<Vec<bool>> = (0..src.len() + tgt.len()).map(bit).collect();
            if let Some(mut all) = all {
                let t = all.split_off(src.len());
                return Ok((all, t));
            }
        }
        tracing::warn!(
            "{}: stale or unreadable overlap cache entry, recomputing",
            cache.display()
        );
    }
    let (s, t) = overlap_masks(src, tgt, pose, radius);
    let mut b = MAGIC.to_vec();
    b.extend_from_slice(&(src.len() as u32).to_le_bytes());
    b.extend_from_slice(&(tgt.len() as u32).to_le_bytes());
    let mut bits = vec![0u8; (s.len() + t.len()).div_ceil(8)];
    for (i, &v) in s.iter().chain(&t).enumerate() {
        bits[i / 8] |= (v as u8) << (i % 8);
    }
    b.extend_from_slice(&bits);
    write_atomic(cache, &b)?;
    Ok((s, t))
}

/// 3DMatch pairs over fragments in `root`, with cached ground-truth overlap masks.
#[derive(Debug, Clone)]
pub struct ThreeDMatchDataset {
    /// Fragment paths are relative to this folder.
    pub root: PathBuf,
    pub pairs: Vec<MetaPair>,
    pub steps: Vec<Augment>,
    /// Radius of the overlap masks (0.0375 m).
    pub overlap_radius: f32,
    /// Folder of the mask cache entries (`pair_<index>.mask`).
    pub cache: PathBuf,
    /// Voxel size applied on reading (the original `.ply` fragments are not voxelized).
    pub voxel: Option<f32>,
}

impl ThreeDMatchDataset {
    pub fn read(&self, rel: &str) -> Result<Vec<[f32; 3]>, String> {
        let cloud = read_cloud(&self.root.join(rel), None).map_err(|e| e.to_string())?;
        if cloud.is_empty() {
            return Err(format!("{}: the fragment has no points", self.root.join(rel).display()));
        }
        Ok(match self.voxel {
            Some(dl) => voxel_subsample(&cloud.points, dl),
            None => cloud.points,
        })
    }
}

impl PairDataset for ThreeDMatchDataset {
    fn len(&self) -> usize {
        self.pairs.len()
    }

    fn get(&self, index: usize, seed: u64) -> Result<PairSample, String> {
        let p = item(&self.pairs, index, "3DMatch")?;
        let (src, tgt) = (self.read(&p.src)?, self.read(&p.tgt)?);
        let entry = self.cache.join(format!("pair_{index:06}.mask"));
        let (so, to) = cached_masks(&entry, &src, &tgt, &p.pose, self.overlap_radius).map_err(|e| e.to_string())?;
        let sample = PairSample {
            src,
            tgt,
            pose: p.pose,
            src_overlap: Some(so),
            tgt_overlap: Some(to),
            raw: None,
        };
        Ok(Working::from_sample(sample).run(&self.steps, seed).into_sample(None))
    }
}
