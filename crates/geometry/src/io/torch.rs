//! The legacy (non-zip) `torch.save` stream: pickles of the magic number, the protocol
//! version (1001), a sys-info dict, the saved object, then the list of tensor storage keys.
//! The 3DMatch release stores each fragment as a numpy float64 `(N, 3)` array this way.

use super::npy::Array;
use super::pickle::{self, Value};
use crate::cloud::PointCloud;
use crate::error::ParseError;

/// `0x1950a86a20f9469cfc6c`, little-endian bytes of torch's legacy magic number.
const MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
const PROTOCOL: i64 = 1001;

/// The saved object of a legacy `torch.save` stream.
pub fn parse_object(bytes: &[u8]) -> Result<Value, ParseError> {
    if bytes.starts_with(b"PK\x03\x04") {
        return Err(ParseError::offset(
            0,
            "this is a zip-format torch.save file; superreg reads the legacy format \
             (torch.save(..., _use_new_zipfile_serialization=False)) or .npy",
        ));
    }
    let (magic, pos) = pickle::parse_at(bytes, 0)?;
    let magic_ok = match &magic {
        Value::BigInt(b) => b.as_slice() == MAGIC,
        _ => false,
    };
    if !magic_ok {
        return Err(ParseError::offset(
            0,
            "not a legacy torch.save stream (wrong magic number)",
        ));
    }
    let (proto, pos2) = pickle::parse_at(bytes, pos)?;
    if proto.as_i64() != Some(PROTOCOL) {
        return Err(ParseError::offset(
            pos,
            format!("unsupported torch protocol {proto:?}, expected {PROTOCOL}"),
        ));
    }
    let (info, pos3) = pickle::parse_at(bytes, pos2)?;
    if info.get("little_endian") == Some(&Value::Bool(false)) {
        return Err(ParseError::offset(pos2, "big-endian torch files are not supported"));
    }
    let (object, pos4) = pickle::parse_at(bytes, pos3)?;
    let (keys, _) = pickle::parse_at(bytes, pos4)?;
    if keys.as_seq().is_some_and(|k| !k.is_empty()) {
        return Err(ParseError::offset(
            pos4,
            "the file holds torch tensors; superreg reads numpy arrays saved with torch.save",
        ));
    }
    Ok(object)
}

/// Finds the point array: the object itself, or a dict entry named like one.
fn point_array(v: &Value) -> Option<&Array> {
    v.as_array().or_else(|| {
        ["points", "xyz", "pcd", "pts", "coords"]
            .iter()
            .find_map(|k| v.get(k).and_then(Value::as_array))
    })
}

pub fn parse_cloud(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    let obj = parse_object(bytes)?;
    let array = point_array(&obj).ok_or_else(|| {
        ParseError::whole(format!(
            "expected a numpy (N, 3) array (or a dict with `points`), found a {}",
            obj.kind()
        ))
    })?;
    Ok(PointCloud::from_points(array.to_points()?))
}
