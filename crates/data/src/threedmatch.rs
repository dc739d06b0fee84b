//! The pair lists of the widely used preprocessed 3DMatch release (`train_info.pkl`,
//! `val_info.pkl`, `test_3DMatch_info.pkl`, `test_3DLoMatch_info.pkl`): a pickled dict of
//! parallel lists `src`, `tgt` (relative fragment paths), `rot` (3x3), `trans` (3x1) and
//! `overlap`. The pose maps the source fragment into the target fragment.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use superreg_geometry::io::pickle::{self, Value};
use superreg_geometry::io::read_bytes;
use superreg_geometry::{Error, ParseError, Rigid};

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
