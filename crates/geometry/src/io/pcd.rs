//! PCD (Point Cloud Library): ascii, binary and binary_compressed (LZF) data.

use super::bytes::{Cursor, Scalar, capacity, count, number};
use super::columns::Columns;
use super::lzf;
use crate::cloud::PointCloud;
use crate::error::ParseError;

#[derive(Debug, Clone)]
struct Field {
    name: String,
    ty: Scalar,
    count: usize,
}

#[derive(Debug, PartialEq, Eq, Clone, Copy)]
enum Data {
    Ascii,
    Binary,
    Compressed,
}

fn field_type(ty: &str, size: usize, line: usize) -> Result<Scalar, ParseError> {
    Ok(match (ty, size) {
        ("I", 1) => Scalar::I8,
        ("U", 1) => Scalar::U8,
        ("I", 2) => Scalar::I16,
        ("U", 2) => Scalar::U16,
        ("I", 4) => Scalar::I32,
        ("U", 4) => Scalar::U32,
        ("I", 8) => Scalar::I64,
        ("U", 8) => Scalar::U64,
        ("F", 4) => Scalar::F32,
        ("F", 8) => Scalar::F64,
        _ => {
            return Err(ParseError::line(
                line,
                format!("unsupported PCD field type {ty} of size {size}"),
            ));
        }
    })
}

/// Parses a PCD file (positions, plus normals and intensity when present).
pub fn parse(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    let mut cur = Cursor::new(bytes);
    let (mut names, mut sizes, mut types, mut counts) = (None, None, None, None);
    let (mut width, mut height, mut points) = (None, None, None);
    let mut line_no = 0;
    let data = loop {
        let raw = cur
            .line()
            .map_err(|_| ParseError::line(line_no + 1, "the PCD header has no DATA line"))?;
        line_no += 1;
        let text = std::str::from_utf8(raw).map_err(|_| ParseError::line(line_no, "PCD header line is not text"))?;
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let mut tok = text.split_whitespace();
        let key = tok.next().unwrap_or_default().to_ascii_uppercase();
        let rest: Vec<String> = tok.map(str::to_string).collect();
        let ln = line_no;
        let one = |what: &str| -> Result<usize, ParseError> {
            rest.first()
                .ok_or_else(|| ParseError::line(ln, format!("{what} needs a value")))
                .and_then(|t| count(t, ln, what))
        };
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => names = Some(rest.clone()),
            "SIZE" => {
                sizes = Some(
                    rest.iter()
                        .map(|t| count(t, ln, "SIZE"))
                        .collect::<Result<Vec<_>, _>>()?,
                )
            }
            "TYPE" => types = Some(rest.clone()),
            "COUNT" => {
                counts = Some(
                    rest.iter()
                        .map(|t| count(t, ln, "COUNT"))
                        .collect::<Result<Vec<_>, _>>()?,
                )
            }
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => points = Some(one("POINTS")?),
            "DATA" => {
                break match rest.first().map(|s| s.as_str()) {
                    Some("ascii") => Data::Ascii,
                    Some("binary") => Data::Binary,
                    Some("binary_compressed") => Data::Compressed,
                    other => {
                        return Err(ParseError::line(
                            ln,
                            format!("unknown PCD DATA kind `{}`", other.unwrap_or("")),
                        ));
                    }
                };
            }
            other => return Err(ParseError::line(ln, format!("unknown PCD header keyword `{other}`"))),
        }
    };
    let names = names.ok_or_else(|| ParseError::field("FIELDS", "missing from the PCD header"))?;
    let sizes = sizes.ok_or_else(|| ParseError::field("SIZE", "missing from the PCD header"))?;
    let types = types.ok_or_else(|| ParseError::field("TYPE", "missing from the PCD header"))?;
    let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
    if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(ParseError::field(
            "FIELDS",
            format!(
                "{} fields but {} sizes, {} types and {} counts",
                names.len(),
                sizes.len(),
                types.len(),
                counts.len()
            ),
        ));
    }
    let fields: Vec<Field> = (0..names.len())
        .map(|i| {
            Ok(Field {
                name: names[i].clone(),
                ty: field_type(&types[i], sizes[i], line_no)?,
                count: counts[i],
            })
        })
        .collect::<Result<_, ParseError>>()?;
    let n = match (points, width, height) {
        (Some(p), Some(w), Some(h)) if w.checked_mul(h) != Some(p) => {
            return Err(ParseError::field(
                "POINTS",
                format!("POINTS {p} disagrees with WIDTH {w} x HEIGHT {h}"),
            ));
        }
        (Some(p), _, _) => p,
        (None, Some(w), Some(h)) => w
            .checked_mul(h)
            .ok_or_else(|| ParseError::field("WIDTH", "WIDTH x HEIGHT overflows"))?,
        _ => {
            return Err(ParseError::field(
                "POINTS",
                "the PCD header gives neither POINTS nor WIDTH and HEIGHT",
            ));
        }
    };
    let names: Vec<Option<&str>> = fields.iter().map(|f| Some(f.name.as_str())).collect();
    let Columns {
        xyz,
        normals,
        intensity,
    } = Columns::find(&names).ok_or_else(|| ParseError::field("FIELDS", "the PCD needs fields x, y and z"))?;
    // Value offset of each field's first component within a point's flattened values.
    let mut first = Vec::with_capacity(fields.len());
    let mut per_point = 0usize;
    for f in &fields {
        first.push(per_point);
        per_point += f.count;
    }
    let record: usize = fields.iter().map(|f| f.ty.size() * f.count).sum();
    let mut cloud = PointCloud {
        points: Vec::with_capacity(capacity(n, cur.remaining(), record.max(1))),
        normals: normals.map(|_| Vec::new()),
        intensity: intensity.map(|_| Vec::new()),
        colors: None,
    };
    let mut push = |vals: &[f64]| {
        cloud.points.push(xyz.map(|i| vals[first[i]] as f32));
        if let (Some(v), Some(idx)) = (cloud.normals.as_mut(), normals) {
            v.push(idx.map(|i| vals[first[i]] as f32));
        }
        if let (Some(v), Some(i)) = (cloud.intensity.as_mut(), intensity) {
            v.push(vals[first[i]] as f32);
        }
    };
    let mut vals = vec![0.0f64; per_point];
    match data {
        Data::Ascii => {
            let body = super::bytes::utf8(&bytes[cur.pos..])?;
            let mut lines = body.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
            for k in 0..n {
                let Some((i, line)) = lines.next() else {
                    return Err(ParseError::line(
                        line_no + body.lines().count(),
                        format!("the file ends after {k} of {n} points"),
                    ));
                };
                let ln = line_no + i + 1;
                let toks: Vec<&str> = line.split_whitespace().collect();
                if toks.len() < per_point {
                    return Err(ParseError::line(
                        ln,
                        format!("expected {per_point} values, found {}", toks.len()),
                    ));
                }
                for (v, t) in vals.iter_mut().zip(&toks) {
                    *v = number(t, ln, "PCD value")?;
                }
                push(&vals);
            }
        }
        Data::Binary => {
            if n.checked_mul(record).is_none_or(|b| b > cur.remaining()) {
                return Err(ParseError::offset(
                    cur.pos,
                    format!(
                        "{n} points of {record} bytes declared, but only {} bytes follow",
                        cur.remaining()
                    ),
                ));
            }
            for _ in 0..n {
                let mut k = 0;
                for f in &fields {
                    for _ in 0..f.count {
                        vals[k] = f.ty.decode(cur.take(f.ty.size())?, false);
                        k += 1;
                    }
                }
                push(&vals);
            }
        }
        Data::Compressed => {
            let at = cur.pos;
            let compressed = cur.u32_le()? as usize;
            let uncompressed = cur.u32_le()? as usize;
            if n.checked_mul(record) != Some(uncompressed) {
                return Err(ParseError::offset(
                    at,
                    format!(
                        "compressed block holds {uncompressed} bytes, but {n} points of {record} bytes need {}",
                        n.saturating_mul(record)
                    ),
                ));
            }
            // LZF expands at most ~33x per back-reference byte pair: bound lying headers.
            if uncompressed > compressed.saturating_mul(300) + 1024 {
                return Err(ParseError::offset(
                    at,
                    format!("implausible compression ratio: {compressed} -> {uncompressed} bytes"),
                ));
            }
            let block_at = cur.pos;
            let block = cur.take(compressed)?;
            let raw = lzf::decompress(block, uncompressed, block_at)?;
            // Column-major: all values of field 0, then field 1, ...
            let mut col_start = Vec::with_capacity(fields.len());
            let mut off = 0;
            for f in &fields {
                col_start.push(off);
                off += n * f.count * f.ty.size();
            }
            for p in 0..n {
                let mut k = 0;
                for (fi, f) in fields.iter().enumerate() {
                    let s = f.ty.size();
                    for c in 0..f.count {
                        let o = col_start[fi] + (p * f.count + c) * s;
                        vals[k] = f.ty.decode(&raw[o..o + s], false);
                        k += 1;
                    }
                }
                push(&vals);
            }
        }
    }
    Ok(cloud)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    const HEAD: &str = "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\n";
    const PTS: [[f32; 4]; 2] = [[1.0, 2.0, 3.0, 0.5], [-1.0, 0.0, 9.5, 1.0]];

    #[test]
    fn ascii_binary_and_compressed_agree() {
        let ascii = format!("{HEAD}DATA ascii\n1 2 3 0.5\n-1 0 9.5 1\n");
        let mut bin = format!("{HEAD}DATA binary\n").into_bytes();
        for p in PTS {
            for v in p {
                bin.extend_from_slice(&v.to_le_bytes());
            }
        }
        let mut cols = Vec::new();
        for f in 0..4 {
            for p in PTS {
                cols.extend_from_slice(&p[f].to_le_bytes());
            }
        }
        let lz = lzf::literal_stream(&cols);
        let mut comp = format!("{HEAD}DATA binary_compressed\n").into_bytes();
        comp.extend_from_slice(&(lz.len() as u32).to_le_bytes());
        comp.extend_from_slice(&(cols.len() as u32).to_le_bytes());
        comp.extend_from_slice(&lz);
        let a = parse(ascii.as_bytes()).unwrap();
        assert_eq!(a.points, vec![[1.0, 2.0, 3.0], [-1.0, 0.0, 9.5]]);
        assert_eq!(a.intensity, Some(vec![0.5, 1.0]));
        assert_eq!(parse(&bin).unwrap(), a);
        assert_eq!(parse(&comp).unwrap(), a);
        // Truncations and lies.
        assert!(parse(&bin[..bin.len() - 1]).is_err());
        assert!(parse(&comp[..comp.len() - 2]).is_err());
        let lie = String::from_utf8_lossy(&bin)
            .replace("POINTS 2", "POINTS 3")
            .into_bytes();
        assert!(parse(&lie).unwrap_err().message.contains("disagrees"));
        assert!(parse(b"VERSION 0.7\nFIELDS a b\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n").is_err());
    }
}
