//! PCD (Point Cloud Library): ascii, binary and binary_compressed (LZF) data. The colour is
//! PCL's one packed `rgb` / `rgba` field, read from its bits whatever its declared type; the
//! writer writes binary PCD the way PCL does (`rgb` as `F 4` holding `0x00RRGGBB`), so PCL,
//! Open3D and CloudCompare read it back.

use super::bytes::{Cursor, Scalar, capacity, count, number};
use super::color;
use super::columns::Columns;
use super::lzf;
use crate::cloud::PointCloud;
use crate::error::ParseError;

#[derive(Debug, Clone)]
struct Field {
    name: String,
    ty: Scalar,
    count: usize,
    /// PCL's packed colour: its values are the field's raw bits, not the number they spell.
    packed: bool,
}

impl Field {
    /// One binary value of this field (little-endian, as PCL writes), from exactly `ty.size()` bytes.
    fn decode(&self, b: &[u8]) -> f64 {
        if self.packed {
            u32::from_le_bytes(b.try_into().expect("a packed colour is 4 bytes")) as f64
        } else {
            self.ty.decode(b, false)
        }
    }

    /// One ascii value. PCL writes a packed colour as its unsigned integer; a token that is not
    /// one is taken as the float whose bits hold the colour.
    fn parse(&self, tok: &str, line: usize) -> Result<f64, ParseError> {
        if !self.packed {
            return number(tok, line, &self.name);
        }
        match tok.parse::<u32>() {
            Ok(bits) => Ok(bits as f64),
            Err(_) => Ok((number(tok, line, &self.name)? as f32).to_bits() as f64),
        }
    }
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

/// What the header says: the fields, the point count and how the data is stored.
struct Header {
    fields: Vec<Field>,
    points: usize,
    data: Data,
    /// Lines in the header (the ascii body's first line is `lines + 1`).
    lines: usize,
}

/// The header's statements, as written, before they are checked against each other.
#[derive(Default)]
struct Statements {
    names: Option<Vec<String>>,
    sizes: Option<Vec<usize>>,
    types: Option<Vec<String>>,
    counts: Option<Vec<usize>>,
    width: Option<usize>,
    height: Option<usize>,
    points: Option<usize>,
}

fn data_kind(rest: &[String], ln: usize) -> Result<Data, ParseError> {
    match rest.first().map(|s| s.as_str()) {
        Some("ascii") => Ok(Data::Ascii),
        Some("binary") => Ok(Data::Binary),
        Some("binary_compressed") => Ok(Data::Compressed),
        other => Err(ParseError::line(
            ln,
            format!("unknown PCD DATA kind `{}`", other.unwrap_or("")),
        )),
    }
}

/// Reads header lines up to and including `DATA`; returns the statements, the data kind and
/// the number of header lines.
fn read_statements(cur: &mut Cursor) -> Result<(Statements, Data, usize), ParseError> {
    let mut st = Statements::default();
    let mut line_no = 0;
    loop {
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
        let all = |what: &str| rest.iter().map(|t| count(t, ln, what)).collect::<Result<Vec<_>, _>>();
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => st.names = Some(rest.clone()),
            "SIZE" => st.sizes = Some(all("SIZE")?),
            "TYPE" => st.types = Some(rest.clone()),
            "COUNT" => st.counts = Some(all("COUNT")?),
            "WIDTH" => st.width = Some(one("WIDTH")?),
            "HEIGHT" => st.height = Some(one("HEIGHT")?),
            "POINTS" => st.points = Some(one("POINTS")?),
            "DATA" => return Ok((st, data_kind(&rest, ln)?, line_no)),
            other => return Err(ParseError::line(ln, format!("unknown PCD header keyword `{other}`"))),
        }
    }
}

fn fields_of(st: &Statements, line: usize) -> Result<Vec<Field>, ParseError> {
    let missing = |what: &str| ParseError::field(what, "missing from the PCD header");
    let names = st.names.as_ref().ok_or_else(|| missing("FIELDS"))?;
    let sizes = st.sizes.as_ref().ok_or_else(|| missing("SIZE"))?;
    let types = st.types.as_ref().ok_or_else(|| missing("TYPE"))?;
    let counts = st.counts.clone().unwrap_or_else(|| vec![1; names.len()]);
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
    if let Some(i) = counts.iter().position(|&c| c == 0) {
        return Err(ParseError::field(
            "COUNT",
            format!("COUNT 0 for field `{}`: every field holds at least one value", names[i]),
        ));
    }
    (0..names.len())
        .map(|i| {
            Ok(Field {
                name: names[i].clone(),
                ty: field_type(&types[i], sizes[i], line)?,
                count: counts[i],
                packed: false,
            })
        })
        .collect()
}

fn point_count(st: &Statements) -> Result<usize, ParseError> {
    match (st.points, st.width, st.height) {
        (Some(p), Some(w), Some(h)) if w.checked_mul(h) != Some(p) => Err(ParseError::field(
            "POINTS",
            format!("POINTS {p} disagrees with WIDTH {w} x HEIGHT {h}"),
        )),
        (Some(p), _, _) => Ok(p),
        (None, Some(w), Some(h)) => w
            .checked_mul(h)
            .ok_or_else(|| ParseError::field("WIDTH", "WIDTH x HEIGHT overflows")),
        _ => Err(ParseError::field(
            "POINTS",
            "the PCD header gives neither POINTS nor WIDTH and HEIGHT",
        )),
    }
}

fn parse_header(cur: &mut Cursor) -> Result<Header, ParseError> {
    let (st, data, lines) = read_statements(cur)?;
    Ok(Header {
        fields: fields_of(&st, lines)?,
        points: point_count(&st)?,
        data,
        lines,
    })
}

/// Where a point's colour comes from.
#[derive(Clone, Copy)]
enum ColorSource {
    /// Separate channels, with the factor that brings each to 0..255.
    Channels([usize; 3], [f64; 3]),
    /// PCL's packed `0x00RRGGBB`.
    Packed(usize),
}

/// Turns each point's flattened field values into the cloud's attributes.
struct Sink {
    cloud: PointCloud,
    cols: Columns,
    color: Option<ColorSource>,
    /// Value offset of each field's first component within a point's flattened values.
    first: Vec<usize>,
    per_point: usize,
}

impl Sink {
    /// Finds the attributes among the fields; marks a packed colour field so it is read as bits.
    fn new(fields: &mut [Field], cap: usize) -> Result<Sink, ParseError> {
        let names: Vec<Option<&str>> = fields.iter().map(|f| Some(f.name.as_str())).collect();
        let cols =
            Columns::find(&names).ok_or_else(|| ParseError::field("FIELDS", "the PCD needs fields x, y and z"))?;
        let color = match (cols.colors, cols.packed_rgb) {
            (Some(c), _) => Some(ColorSource::Channels(c, c.map(|i| color::scale_of(fields[i].ty)))),
            (None, Some(i)) => {
                let f = &mut fields[i];
                if f.ty.size() != 4 || f.count != 1 {
                    return Err(ParseError::field(
                        &f.name,
                        format!(
                            "a packed colour must be one 4-byte value, not {} of {} bytes",
                            f.count,
                            f.ty.size()
                        ),
                    ));
                }
                f.packed = true;
                Some(ColorSource::Packed(i))
            }
            (None, None) => None,
        };
        let mut first = Vec::with_capacity(fields.len());
        let mut per_point = 0usize;
        for f in fields.iter() {
            first.push(per_point);
            per_point += f.count;
        }
        let cloud = PointCloud {
            points: Vec::with_capacity(cap),
            normals: cols.normals.map(|_| Vec::new()),
            intensity: cols.intensity.map(|_| Vec::new()),
            colors: color.map(|_| Vec::new()),
        };
        Ok(Sink {
            cloud,
            cols,
            color,
            first,
            per_point,
        })
    }

    fn push(&mut self, vals: &[f64]) {
        let at = |i: usize| vals[self.first[i]];
        let cloud = &mut self.cloud;
        cloud.points.push(self.cols.xyz.map(|i| at(i) as f32));
        if let (Some(v), Some(idx)) = (cloud.normals.as_mut(), self.cols.normals) {
            v.push(idx.map(|i| at(i) as f32));
        }
        if let (Some(v), Some(i)) = (cloud.intensity.as_mut(), self.cols.intensity) {
            v.push(at(i) as f32);
        }
        if let (Some(v), Some(src)) = (cloud.colors.as_mut(), self.color) {
            v.push(match src {
                ColorSource::Channels(idx, scale) => [0, 1, 2].map(|k| color::channel(at(idx[k]), scale[k])),
                ColorSource::Packed(i) => color::unpack_rgb(at(i) as u32),
            });
        }
    }
}

/// Values and bytes a point holds by the header's `COUNT` and `SIZE`, refused when they overflow
/// or when one point (of `points` > 0) would not fit in the `remaining` bytes of data (a lying `COUNT` must not
/// make the reader allocate what the file cannot hold). An ascii value takes at least two bytes.
fn point_size(fields: &[Field], data: Data, remaining: usize, points: usize) -> Result<(usize, usize), ParseError> {
    let mut values = 0usize;
    let mut bytes = 0usize;
    for f in fields {
        values = values.checked_add(f.count).ok_or_else(|| too_big(f))?;
        bytes = f
            .count
            .checked_mul(f.ty.size())
            .and_then(|b| b.checked_add(bytes))
            .ok_or_else(|| too_big(f))?;
    }
    let least = match data {
        Data::Ascii => values.saturating_mul(2).saturating_sub(1),
        // A compressed block is bounded by its own ratio check; its values still need a buffer.
        Data::Binary | Data::Compressed => bytes,
    };
    if points > 0
        && least
            > remaining
                .max(1)
                .saturating_mul(if data == Data::Compressed { 300 } else { 1 })
    {
        let widest = fields.iter().max_by_key(|f| f.count).expect("a point has fields");
        return Err(ParseError::field(
            "COUNT",
            format!(
                "{} values a point ({} of `{}`) cannot fit in the {remaining} bytes of data",
                values, widest.count, widest.name
            ),
        ));
    }
    Ok((values, bytes))
}

fn too_big(f: &Field) -> ParseError {
    ParseError::field(
        "COUNT",
        format!("COUNT {} of `{}` overflows a point's size", f.count, f.name),
    )
}

/// Parses a PCD file (positions, plus normals, intensity and colours when present).
pub fn parse(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    let mut cur = Cursor::new(bytes);
    let mut h = parse_header(&mut cur)?;
    let (values, record) = point_size(&h.fields, h.data, cur.remaining(), h.points)?;
    let mut sink = Sink::new(&mut h.fields, capacity(h.points, cur.remaining(), record.max(1)))?;
    debug_assert_eq!(sink.per_point, values);
    if h.points == 0 {
        return Ok(sink.cloud);
    }
    match h.data {
        Data::Ascii => read_ascii(&bytes[cur.pos..], &h, &mut sink)?,
        Data::Binary => read_binary(&mut cur, &h, record, &mut sink)?,
        Data::Compressed => read_compressed(&mut cur, &h, record, &mut sink)?,
    }
    Ok(sink.cloud)
}

fn read_ascii(body: &[u8], h: &Header, sink: &mut Sink) -> Result<(), ParseError> {
    let body = super::bytes::utf8(body)?;
    let n = h.points;
    let mut lines = body.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let mut vals = vec![0.0f64; sink.per_point];
    for k in 0..n {
        let Some((i, line)) = lines.next() else {
            return Err(ParseError::line(
                h.lines + body.lines().count(),
                format!("the file ends after {k} of {n} points"),
            ));
        };
        let ln = h.lines + i + 1;
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() < vals.len() {
            return Err(ParseError::line(
                ln,
                format!("expected {} values, found {}", vals.len(), toks.len()),
            ));
        }
        let mut toks = toks.into_iter();
        let mut slot = vals.iter_mut();
        for f in &h.fields {
            for (v, t) in slot.by_ref().zip(toks.by_ref()).take(f.count) {
                *v = f.parse(t, ln)?;
            }
        }
        sink.push(&vals);
    }
    Ok(())
}

fn read_binary(cur: &mut Cursor, h: &Header, record: usize, sink: &mut Sink) -> Result<(), ParseError> {
    let n = h.points;
    if n.checked_mul(record).is_none_or(|b| b > cur.remaining()) {
        return Err(ParseError::offset(
            cur.pos,
            format!(
                "{n} points of {record} bytes declared, but only {} bytes follow",
                cur.remaining()
            ),
        ));
    }
    let mut vals = vec![0.0f64; sink.per_point];
    for _ in 0..n {
        let mut k = 0;
        for f in &h.fields {
            for _ in 0..f.count {
                vals[k] = f.decode(cur.take(f.ty.size())?);
                k += 1;
            }
        }
        sink.push(&vals);
    }
    Ok(())
}

fn read_compressed(cur: &mut Cursor, h: &Header, record: usize, sink: &mut Sink) -> Result<(), ParseError> {
    let n = h.points;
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
    let mut col_start = Vec::with_capacity(h.fields.len());
    let mut off = 0;
    for f in &h.fields {
        col_start.push(off);
        off += n * f.count * f.ty.size();
    }
    let mut vals = vec![0.0f64; sink.per_point];
    for p in 0..n {
        let mut k = 0;
        for (fi, f) in h.fields.iter().enumerate() {
            let s = f.ty.size();
            for c in 0..f.count {
                let o = col_start[fi] + (p * f.count + c) * s;
                vals[k] = f.decode(&raw[o..o + s]);
                k += 1;
            }
        }
        sink.push(&vals);
    }
    Ok(())
}

/// Binary PCD (v0.7): float x y z, then `normal_x normal_y normal_z`, `rgb` (PCL's packed
/// `0x00RRGGBB` in an `F 4` field) and `intensity` when present.
pub fn to_bytes(cloud: &PointCloud) -> Vec<u8> {
    let mut fields = vec!["x", "y", "z"];
    if cloud.normals.is_some() {
        fields.extend(["normal_x", "normal_y", "normal_z"]);
    }
    if cloud.colors.is_some() {
        fields.push("rgb");
    }
    if cloud.intensity.is_some() {
        fields.push("intensity");
    }
    let k = fields.len();
    let repeat = |v: &str| vec![v; k].join(" ");
    let n = cloud.len();
    let head = format!(
        "# .PCD v0.7 - Point Cloud Data file format (written by superreg)\nVERSION 0.7\nFIELDS {}\nSIZE {}\nTYPE {}\nCOUNT {}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n",
        fields.join(" "),
        repeat("4"),
        repeat("F"),
        repeat("1"),
    );
    let mut out = head.into_bytes();
    out.reserve(n * 4 * k);
    for i in 0..n {
        let mut put = |v: f32| out.extend_from_slice(&v.to_le_bytes());
        cloud.points[i].iter().for_each(|&v| put(v));
        if let Some(nr) = &cloud.normals {
            nr[i].iter().for_each(|&v| put(v));
        }
        if let Some(c) = &cloud.colors {
            put(f32::from_bits(color::pack_rgb(c[i])));
        }
        if let Some(v) = &cloud.intensity {
            put(v[i]);
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::io::tests::full_cloud;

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

    /// A `COUNT` the data cannot hold, at the integer limit (the size wrapped) or just huge (the
    /// reader asked for 800 GB before reading a point), is refused by name; an empty cloud with
    /// a wide field still reads.
    #[test]
    fn counts_the_data_cannot_hold_are_refused_before_allocating() {
        let head = |count: &str, data: &str| {
            format!(
                "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 {count}\nWIDTH 200\nHEIGHT 1\nPOINTS 200\nDATA {data}\n"
            )
        };
        let mut binary = head("18446744073709551615", "binary").into_bytes();
        binary.extend(std::iter::repeat_n(0u8, 200 * 12));
        let e = parse(&binary).unwrap_err();
        assert!(
            e.to_string().contains("COUNT") && e.message.contains("overflows"),
            "{e}"
        );
        let ascii = head("99999999999", "ascii") + &"1 2 3\n".repeat(200);
        let e = parse(ascii.as_bytes()).unwrap_err();
        assert!(
            e.to_string().contains("COUNT") && e.message.contains("cannot fit in the 1200 bytes"),
            "{e}"
        );
        let empty = head("1000", "binary").replace("200", "0");
        assert!(parse(empty.as_bytes()).unwrap().is_empty());
    }

    #[test]
    fn binary_round_trip_with_every_attribute() {
        for c in [full_cloud(), PointCloud::from_points(full_cloud().points)] {
            assert_eq!(parse(&to_bytes(&c)).unwrap(), c);
        }
        let head = String::from_utf8_lossy(&to_bytes(&full_cloud())).into_owned();
        assert!(head.contains(
            "FIELDS x y z normal_x normal_y normal_z rgb intensity\nSIZE 4 4 4 4 4 4 4 4\nTYPE F F F F F F F F\n"
        ));
    }

    /// A PCL `PointXYZRGB` cloud as `pcl::io::savePCDFile` writes it: the colour's bits
    /// (alpha 255 in the top byte for `rgba`) in a float or unsigned field.
    #[test]
    fn pcl_packed_colours() {
        let colour = 0x00C8_6420u32; // r 200, g 100, b 32
        for (name, ty, bits) in [
            ("rgb", "F", colour),
            ("rgb", "U", colour),
            ("rgba", "U", colour | 0xFF00_0000),
        ] {
            let mut b = format!("VERSION 0.7\nFIELDS x y z {name}\nSIZE 4 4 4 4\nTYPE F F F {ty}\nCOUNT 1 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n").into_bytes();
            for v in [1.0f32, 2.0, 3.0] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.extend_from_slice(&bits.to_le_bytes());
            let c = parse(&b).unwrap();
            assert_eq!(c.colors, Some(vec![[200, 100, 32]]), "{name} {ty}");
            assert_eq!(c.points, vec![[1.0, 2.0, 3.0]]);
        }
        // PCL's ascii writer prints the packed colour as an unsigned integer; others print the float.
        let float = f32::from_bits(colour);
        for tok in [colour.to_string(), format!("{float:e}")] {
            let a = format!(
                "VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nWIDTH 1\nHEIGHT 1\nDATA ascii\n1 2 3 {tok}\n"
            );
            assert_eq!(parse(a.as_bytes()).unwrap().colors, Some(vec![[200, 100, 32]]), "{tok}");
        }
        let wide = "VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 8\nTYPE F F F F\nPOINTS 1\nDATA ascii\n1 2 3 4\n";
        let e = parse(wide.as_bytes()).unwrap_err();
        assert_eq!(e.location, crate::error::Location::Field("rgb".into()), "{e}");
    }
}
