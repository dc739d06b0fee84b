//! NumPy `.npy` arrays: read f32/f64 in either byte order and C or Fortran order (format
//! versions 1-3); write version 1.0 little-endian C-order arrays.

use super::bytes::Cursor;
use crate::cloud::PointCloud;
use crate::error::ParseError;

/// A numeric array with its shape; values are stored in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Array {
    /// Rows of an `(N, C >= 3)` array as points (the first three columns).
    pub fn to_points(&self) -> Result<Vec<[f32; 3]>, ParseError> {
        match self.shape.as_slice() {
            [_, c] if *c >= 3 => Ok(self
                .data
                .chunks_exact(*c)
                .map(|r| [r[0] as f32, r[1] as f32, r[2] as f32])
                .collect()),
            s => Err(ParseError::field(
                "shape",
                format!("expected an (N, 3) array of points, found shape {s:?}"),
            )),
        }
    }
}

/// Element types a point array may have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F32,
    F64,
}

impl Dtype {
    pub fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F64 => 8,
        }
    }
}

/// Parses a numpy type string such as `<f8`; returns the type and whether it is big-endian.
pub fn parse_descr(descr: &str) -> Option<(Dtype, bool)> {
    let (order, ty) = descr.split_at_checked(descr.len().checked_sub(2)?)?;
    let big = match order {
        "<" | "|" | "=" | "" => false,
        ">" => true,
        _ => return None,
    };
    let ty = match ty {
        "f4" => Dtype::F32,
        "f8" => Dtype::F64,
        _ => return None,
    };
    Some((ty, big))
}

/// Decodes raw element bytes into f64 values (in storage order).
pub fn decode(raw: &[u8], ty: Dtype, big: bool) -> Vec<f64> {
    match ty {
        Dtype::F32 => raw
            .chunks_exact(4)
            .map(|c| {
                let a = c.try_into().expect("4 bytes");
                (if big {
                    f32::from_be_bytes(a)
                } else {
                    f32::from_le_bytes(a)
                }) as f64
            })
            .collect(),
        Dtype::F64 => raw
            .chunks_exact(8)
            .map(|c| {
                let a = c.try_into().expect("8 bytes");
                if big {
                    f64::from_be_bytes(a)
                } else {
                    f64::from_le_bytes(a)
                }
            })
            .collect(),
    }
}

/// Reorders Fortran (column-major) values into C order.
pub fn fortran_to_c(values: Vec<f64>, shape: &[usize]) -> Vec<f64> {
    if shape.len() < 2 {
        return values;
    }
    let n = values.len();
    let mut out = vec![0.0; n];
    // Strides of the Fortran layout.
    let mut fstride = vec![1usize; shape.len()];
    for k in 1..shape.len() {
        fstride[k] = fstride[k - 1] * shape[k - 1];
    }
    let mut idx = vec![0usize; shape.len()];
    for o in out.iter_mut() {
        let src: usize = idx.iter().zip(&fstride).map(|(i, s)| i * s).sum();
        *o = values[src];
        for k in (0..shape.len()).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    out
}

fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header
        .find(&format!("'{key}'"))
        .or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = &header[at + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    Some(rest)
}

/// Parses a `.npy` array.
pub fn parse_array(bytes: &[u8]) -> Result<Array, ParseError> {
    let mut cur = Cursor::new(bytes);
    if cur.take(6).ok() != Some(b"\x93NUMPY".as_slice()) {
        return Err(ParseError::offset(0, "not a .npy file (missing the \\x93NUMPY magic)"));
    }
    let major = cur.u8()?;
    let _minor = cur.u8()?;
    let header_len = match major {
        1 => cur.u16_le()? as usize,
        2 | 3 => cur.u32_le()? as usize,
        v => return Err(ParseError::offset(6, format!("unsupported .npy format version {v}"))),
    };
    let hstart = cur.pos;
    let header = std::str::from_utf8(cur.take(header_len)?)
        .map_err(|_| ParseError::offset(hstart, "the .npy header is not text"))?;
    let descr =
        dict_value(header, "descr").ok_or_else(|| ParseError::field("descr", "missing from the .npy header"))?;
    let descr = descr
        .trim_start_matches(['\'', '"'])
        .split(['\'', '"'])
        .next()
        .unwrap_or_default();
    let (ty, big) = parse_descr(descr).ok_or_else(|| {
        ParseError::field(
            "descr",
            format!("unsupported dtype `{descr}`; expected float32 or float64 (<f4, >f4, <f8, >f8)"),
        )
    })?;
    let fortran = dict_value(header, "fortran_order")
        .ok_or_else(|| ParseError::field("fortran_order", "missing from the .npy header"))?
        .starts_with("True");
    let shape_txt =
        dict_value(header, "shape").ok_or_else(|| ParseError::field("shape", "missing from the .npy header"))?;
    let inner = shape_txt
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| ParseError::field("shape", format!("cannot read the shape `{shape_txt}`")))?;
    let shape: Vec<usize> = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| ParseError::field("shape", format!("`{s}` is not a dimension")))
        })
        .collect::<Result<_, _>>()?;
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| ParseError::field("shape", "the element count overflows"))?;
    let nbytes = count
        .checked_mul(ty.size())
        .ok_or_else(|| ParseError::field("shape", "the byte size overflows"))?;
    if nbytes > cur.remaining() {
        return Err(ParseError::offset(
            cur.pos,
            format!(
                "shape {shape:?} needs {nbytes} bytes of data, but only {} follow",
                cur.remaining()
            ),
        ));
    }
    let values = decode(cur.take(nbytes)?, ty, big);
    let data = if fortran { fortran_to_c(values, &shape) } else { values };
    Ok(Array { shape, data })
}

/// Parses an `(N, 3)` (or wider) `.npy` array as a point cloud.
pub fn parse_cloud(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    Ok(PointCloud::from_points(parse_array(bytes)?.to_points()?))
}

/// Serialises a C-order array as `.npy` version 1.0 (`<f4` or `<f8`).
pub fn to_bytes(shape: &[usize], data: &[f64], dtype: Dtype) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_txt = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let descr = match dtype {
        Dtype::F32 => "<f4",
        Dtype::F64 => "<f8",
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_txt}, }}");
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &v in data {
        match dtype {
            Dtype::F32 => out.extend_from_slice(&(v as f32).to_le_bytes()),
            Dtype::F64 => out.extend_from_slice(&v.to_le_bytes()),
        }
    }
    out
}

/// The points of a cloud as an `(N, 3)` array.
pub fn cloud_to_bytes(cloud: &PointCloud, dtype: Dtype) -> Vec<u8> {
    let data: Vec<f64> = cloud.points.iter().flat_map(|p| p.map(f64::from)).collect();
    to_bytes(&[cloud.len(), 3], &data, dtype)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hand_made(descr: &str, fortran: bool, shape: &str, payload: &[u8]) -> Vec<u8> {
        let h = format!(
            "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}\n",
            if fortran { "True" } else { "False" }
        );
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(h.len() as u16).to_le_bytes());
        b.extend_from_slice(h.as_bytes());
        b.extend_from_slice(payload);
        b
    }

    #[test]
    fn round_trip_both_dtypes() {
        let data = [1.0, 2.0, 3.0, 4.0, 5.0, 6.5];
        for dt in [Dtype::F32, Dtype::F64] {
            let b = to_bytes(&[2, 3], &data, dt);
            assert_eq!((b.len() - data.len() * dt.size()) % 64, 0);
            let a = parse_array(&b).unwrap();
            assert_eq!(a.shape, vec![2, 3]);
            assert_eq!(a.data, data);
        }
    }

    #[test]
    fn big_endian_and_fortran_order() {
        // Fortran order of [[1, 2, 3], [4, 5, 6]] is 1 4 2 5 3 6.
        let mut p = Vec::new();
        for v in [1.0f32, 4.0, 2.0, 5.0, 3.0, 6.0] {
            p.extend_from_slice(&v.to_be_bytes());
        }
        let c = parse_cloud(&hand_made(">f4", true, "(2, 3)", &p)).unwrap();
        assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    }

    #[test]
    fn bad_arrays() {
        assert!(
            parse_array(&hand_made("<i4", false, "(1, 3)", &[0; 12]))
                .unwrap_err()
                .message
                .contains("unsupported dtype")
        );
        assert!(parse_array(&hand_made("<f8", false, "(1000000000000, 3)", &[0; 8])).is_err());
        assert!(parse_array(&hand_made("<f8", false, "(99999999999999999999, 3)", &[])).is_err());
        assert!(parse_cloud(&hand_made("<f8", false, "(3,)", &[0; 24])).is_err());
        assert!(parse_array(b"\x93NUMPY\x01\x00\xff\xff").is_err());
        assert!(parse_array(b"hello").is_err());
    }
}
