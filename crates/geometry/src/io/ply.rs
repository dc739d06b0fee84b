//! PLY: ascii, binary little and big endian; any elements and properties besides the vertex
//! positions, normals, intensity and colours are skipped. Writes binary little-endian PLY, with
//! colours as `uchar red green blue`, the properties every PLY tool reads.

use super::bytes::{Cursor, Scalar, capacity, count, number, utf8};
use super::color;
use super::columns::Columns;
use crate::cloud::PointCloud;
use crate::error::ParseError;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Ascii,
    BinaryLe,
    BinaryBe,
}

#[derive(Debug, Clone)]
enum Kind {
    Scalar(Scalar),
    List { len: Scalar, item: Scalar },
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
    /// Header line of the `element` statement, for messages.
    line: usize,
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    /// Byte offset where the body starts.
    body: usize,
    /// Lines in the header (the body's first line is `lines + 1`).
    lines: usize,
}

fn scalar(name: &str, line: usize) -> Result<Scalar, ParseError> {
    Ok(match name {
        "char" | "int8" => Scalar::I8,
        "uchar" | "uint8" => Scalar::U8,
        "short" | "int16" => Scalar::I16,
        "ushort" | "uint16" => Scalar::U16,
        "int" | "int32" => Scalar::I32,
        "uint" | "uint32" => Scalar::U32,
        "float" | "float32" => Scalar::F32,
        "double" | "float64" => Scalar::F64,
        other => return Err(ParseError::line(line, format!("unknown PLY property type `{other}`"))),
    })
}

fn parse_header(bytes: &[u8]) -> Result<Header, ParseError> {
    let mut cur = Cursor::new(bytes);
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut line_no = 0;
    loop {
        if cur.pos > 1 << 20 {
            return Err(ParseError::line(line_no, "no `end_header` in the first MiB"));
        }
        let raw = cur
            .line()
            .map_err(|_| ParseError::line(line_no + 1, "the header has no `end_header` line"))?;
        line_no += 1;
        let text = std::str::from_utf8(raw)
            .map_err(|_| ParseError::line(line_no, "header line is not text"))?
            .trim_end_matches('\r');
        let mut tok = text.split_whitespace();
        let Some(key) = tok.next() else { continue };
        if line_no == 1 {
            if key != "ply" {
                return Err(ParseError::line(1, "not a PLY file: the first line must be `ply`"));
            }
            continue;
        }
        match key {
            "format" => {
                encoding = Some(match tok.next() {
                    Some("ascii") => Encoding::Ascii,
                    Some("binary_little_endian") => Encoding::BinaryLe,
                    Some("binary_big_endian") => Encoding::BinaryBe,
                    other => {
                        return Err(ParseError::line(
                            line_no,
                            format!("unknown PLY format `{}`", other.unwrap_or("")),
                        ));
                    }
                })
            }
            "comment" | "obj_info" => {}
            "element" => {
                let (Some(name), Some(n)) = (tok.next(), tok.next()) else {
                    return Err(ParseError::line(line_no, "expected `element NAME COUNT`"));
                };
                elements.push(Element {
                    name: name.to_string(),
                    count: count(n, line_no, "element count")?,
                    props: Vec::new(),
                    line: line_no,
                });
            }
            "property" => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| ParseError::line(line_no, "`property` before any `element`"))?;
                let parts: Vec<&str> = tok.collect();
                let prop = match parts.as_slice() {
                    ["list", len, item, name] => Property {
                        name: name.to_string(),
                        kind: Kind::List {
                            len: scalar(len, line_no)?,
                            item: scalar(item, line_no)?,
                        },
                    },
                    [ty, name] => Property {
                        name: name.to_string(),
                        kind: Kind::Scalar(scalar(ty, line_no)?),
                    },
                    _ => {
                        return Err(ParseError::line(
                            line_no,
                            "expected `property TYPE NAME` or `property list T T NAME`",
                        ));
                    }
                };
                el.props.push(prop);
            }
            "end_header" => break,
            other => {
                return Err(ParseError::line(
                    line_no,
                    format!("unknown PLY header keyword `{other}`"),
                ));
            }
        }
    }
    let encoding = encoding.ok_or_else(|| ParseError::field("format", "the PLY header has no `format` line"))?;
    Ok(Header {
        encoding,
        elements,
        body: cur.pos,
        lines: line_no,
    })
}

fn layout(el: &Element) -> Result<Columns, ParseError> {
    let names: Vec<Option<&str>> = el
        .props
        .iter()
        .map(|p| matches!(p.kind, Kind::Scalar(_)).then_some(p.name.as_str()))
        .collect();
    Columns::find(&names)
        .ok_or_else(|| ParseError::line(el.line, "the `vertex` element needs scalar properties x, y and z"))
}

fn min_item_size(el: &Element) -> usize {
    el.props
        .iter()
        .map(|p| match p.kind {
            Kind::Scalar(s) => s.size(),
            Kind::List { len, .. } => len.size(),
        })
        .sum()
}

struct Out {
    cloud: PointCloud,
    /// Factor bringing each colour property's values to 0..255 (by its declared type).
    color_scale: [f64; 3],
}

impl Out {
    fn new(lay: &Columns, el: &Element, cap: usize) -> Self {
        let scale = |i: usize| match el.props[i].kind {
            Kind::Scalar(s) => color::scale_of(s),
            Kind::List { .. } => 1.0,
        };
        Out {
            cloud: PointCloud {
                points: Vec::with_capacity(cap),
                normals: lay.normals.map(|_| Vec::with_capacity(cap)),
                intensity: lay.intensity.map(|_| Vec::with_capacity(cap)),
                colors: lay.colors.map(|_| Vec::with_capacity(cap)),
            },
            color_scale: lay.colors.map_or([1.0; 3], |c| c.map(scale)),
        }
    }
    fn push(&mut self, lay: &Columns, vals: &[f64]) {
        if let (Some(c), Some(idx)) = (self.cloud.colors.as_mut(), lay.colors) {
            let s = self.color_scale;
            c.push([0, 1, 2].map(|k| color::channel(vals[idx[k]], s[k])));
        }
        self.cloud.points.push(lay.xyz.map(|i| vals[i] as f32));
        if let (Some(n), Some(idx)) = (self.cloud.normals.as_mut(), lay.normals) {
            n.push(idx.map(|i| vals[i] as f32));
        }
        if let (Some(v), Some(i)) = (self.cloud.intensity.as_mut(), lay.intensity) {
            v.push(vals[i] as f32);
        }
    }
}

/// Parses a PLY file into a point cloud (vertex positions, and normals / intensity / colours
/// when the vertex element has them). Float colour properties are fractions (0..1) of 255.
pub fn parse(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    let header = parse_header(bytes)?;
    let vi = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| ParseError::field("element vertex", "the PLY header declares no `vertex` element"))?;
    let lay = layout(&header.elements[vi])?;
    match header.encoding {
        Encoding::Ascii => parse_ascii(bytes, &header, vi, &lay),
        Encoding::BinaryLe | Encoding::BinaryBe => parse_binary(bytes, &header, vi, &lay),
    }
}

fn parse_binary(bytes: &[u8], h: &Header, vi: usize, lay: &Columns) -> Result<PointCloud, ParseError> {
    let big = h.encoding == Encoding::BinaryBe;
    let mut cur = Cursor::new(bytes);
    cur.pos = h.body;
    let mut vals = Vec::new();
    // Elements after the vertex element are never read.
    for el in &h.elements[..=vi] {
        let min = min_item_size(el);
        if min == 0 {
            continue;
        }
        if el.count > cur.remaining() / min {
            return Err(ParseError::offset(
                cur.pos,
                format!(
                    "element `{}` declares {} items of at least {min} bytes, but only {} bytes follow",
                    el.name,
                    el.count,
                    cur.remaining()
                ),
            ));
        }
        let is_vertex = std::ptr::eq(el, &h.elements[vi]);
        let mut out = is_vertex.then(|| Out::new(lay, el, el.count));
        for _ in 0..el.count {
            vals.clear();
            for p in &el.props {
                match p.kind {
                    Kind::Scalar(s) => vals.push(s.decode(cur.take(s.size())?, big)),
                    Kind::List { len, item } => {
                        let at = cur.pos;
                        let n = len.decode(cur.take(len.size())?, big);
                        if !(n >= 0.0 && n.fract() == 0.0) {
                            return Err(ParseError::offset(
                                at,
                                format!("list `{}` has an invalid length {n}", p.name),
                            ));
                        }
                        let bytes_needed = (n as usize).saturating_mul(item.size());
                        cur.take(bytes_needed)?;
                        vals.push(0.0);
                    }
                }
            }
            if let Some(o) = out.as_mut() {
                o.push(lay, &vals);
            }
        }
        if let Some(o) = out {
            return Ok(o.cloud);
        }
    }
    unreachable!("the vertex element is among the elements read")
}

fn parse_ascii(bytes: &[u8], h: &Header, vi: usize, lay: &Columns) -> Result<PointCloud, ParseError> {
    let text = utf8(&bytes[h.body..]).map_err(|e| match e.location {
        crate::error::Location::Line(l) => ParseError::line(l + h.lines, e.message),
        _ => e,
    })?;
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1 + h.lines, l))
        .filter(|(_, l)| !l.trim().is_empty());
    let mut vals = Vec::new();
    for el in &h.elements[..=vi] {
        let is_vertex = std::ptr::eq(el, &h.elements[vi]);
        let mut out = is_vertex.then(|| Out::new(lay, el, capacity(el.count, text.len(), 6)));
        for k in 0..el.count {
            let Some((ln, line)) = lines.next() else {
                return Err(ParseError::line(
                    h.lines + text.lines().count(),
                    format!("the file ends after {k} of {} `{}` items", el.count, el.name),
                ));
            };
            if !is_vertex {
                continue;
            }
            let mut tok = line.split_whitespace();
            vals.clear();
            for p in &el.props {
                let mut next = || {
                    tok.next()
                        .ok_or_else(|| ParseError::line(ln, format!("too few values for property `{}`", p.name)))
                };
                match p.kind {
                    Kind::Scalar(_) => vals.push(number(next()?, ln, &p.name)?),
                    Kind::List { .. } => {
                        let n = count(next()?, ln, &p.name)?;
                        for _ in 0..n {
                            next()?;
                        }
                        vals.push(0.0);
                    }
                }
            }
            if let Some(o) = out.as_mut() {
                o.push(lay, &vals);
            }
        }
        if let Some(o) = out {
            return Ok(o.cloud);
        }
    }
    unreachable!("the vertex element is among the elements read")
}

/// Binary little-endian PLY with float positions, and normals, `uchar` colours and intensity
/// when present.
pub fn to_bytes(cloud: &PointCloud) -> Vec<u8> {
    let mut head = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by superreg\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
        cloud.len()
    );
    if cloud.normals.is_some() {
        head.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if cloud.colors.is_some() {
        head.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    if cloud.intensity.is_some() {
        head.push_str("property float intensity\n");
    }
    head.push_str("end_header\n");
    let mut out = head.into_bytes();
    for i in 0..cloud.len() {
        let mut put = |v: f32| out.extend_from_slice(&v.to_le_bytes());
        cloud.points[i].iter().for_each(|&v| put(v));
        if let Some(n) = &cloud.normals {
            n[i].iter().for_each(|&v| put(v));
        }
        if let Some(c) = &cloud.colors {
            out.extend_from_slice(&c[i]);
        }
        let mut put = |v: f32| out.extend_from_slice(&v.to_le_bytes());
        if let Some(v) = &cloud.intensity {
            put(v[i]);
        }
    }
    out
}

/// Writes binary PLY atomically, whatever the extension; for a path a user named, use
/// [`super::write_cloud`], which writes the format the extension says.
pub fn write(path: &std::path::Path, cloud: &PointCloud) -> Result<(), crate::Error> {
    super::atomic::write_atomic(path, &to_bytes(cloud))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::tests::full_cloud;

    #[test]
    fn binary_round_trip() {
        let c = full_cloud();
        assert_eq!(parse(&to_bytes(&c)).unwrap(), c);
    }

    #[test]
    fn positions_only_round_trip() {
        let c = PointCloud::from_points(full_cloud().points);
        assert_eq!(parse(&to_bytes(&c)).unwrap(), c);
    }

    #[test]
    fn float_and_diffuse_colours() {
        let text = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty float diffuse_red\nproperty double diffuse_green\nproperty uchar diffuse_blue\nend_header\n0 0 0 1 0.5 7\n1 1 1 0 2 300\n";
        let c = parse(text.as_bytes()).unwrap();
        assert_eq!(c.colors, Some(vec![[255, 128, 7], [0, 255, 255]]));
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty ushort red\nproperty ushort green\nproperty ushort blue\nend_header\n0 0 0 65535 0 257\n";
        assert_eq!(parse(text.as_bytes()).unwrap().colors, Some(vec![[255, 0, 1]]));
    }

    #[test]
    fn ascii_with_faces_and_extra_properties() {
        let text = "ply\r\nformat ascii 1.0\r\ncomment x\r\nobj_info scanner\r\nelement vertex 3\r\nproperty double x\r\nproperty double y\r\nproperty double z\r\nproperty uchar red\r\nproperty list uchar int idx\r\nelement face 1\r\nproperty list uchar int vertex_indices\r\nend_header\r\n0 0 0 255 2 1 2\r\n1 0 0 0 0\r\n0 1 0.5 3 1 7\r\n3 0 1 2\r\n";
        let c = parse(text.as_bytes()).unwrap();
        assert_eq!(c.points, vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]);
        assert!(c.normals.is_none());
    }

    #[test]
    fn big_endian_double_after_a_skipped_element() {
        let mut b = b"ply\nformat binary_big_endian 1.0\nelement range_grid 2\nproperty list uchar int vertex_indices\nelement vertex 1\nproperty double x\nproperty double y\nproperty double z\nproperty ushort flags\nend_header\n".to_vec();
        b.extend_from_slice(&[1, 0, 0, 0, 9]); // list of one int
        b.push(0); // empty list
        for v in [1.5f64, -2.0, 3.25] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        b.extend_from_slice(&7u16.to_be_bytes());
        let c = parse(&b).unwrap();
        assert_eq!(c.points, vec![[1.5, -2.0, 3.25]]);
    }

    #[test]
    fn lying_and_truncated_files_are_errors() {
        let ok = to_bytes(&full_cloud());
        let cut = &ok[..ok.len() - 3];
        let e = parse(cut).unwrap_err();
        assert!(e.message.contains("only"), "{e}");
        let lying = String::from_utf8_lossy(&ok)
            .replace("vertex 3", "vertex 99999999999")
            .into_bytes();
        assert!(parse(&lying).is_err());
        assert!(parse(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n").is_err());
        assert!(parse(b"plx\n").is_err());
        assert!(parse(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n").unwrap_err().message.contains("ends after 1 of 2"));
        assert_eq!(
            parse(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 zz 3\n").unwrap_err().location,
            crate::error::Location::Line(8)
        );
    }
}
