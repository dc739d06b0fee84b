//! XYZ / CSV text: header detection (a first line that is not all numbers names the columns),
//! delimiter detection (comma, semicolon, else whitespace), extra columns ignored. The writer
//! names its columns in a header only when there is more than x y z, so plain `.xyz` output
//! stays readable by tools that expect three numbers a line, and writes each f32 in its
//! shortest exact form, so a round trip loses nothing.

use std::fmt::Write as _;

use super::bytes::{number, number_f32, utf8};
use super::color;
use super::columns::Columns;
use crate::cloud::PointCloud;
use crate::error::ParseError;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Delim {
    Comma,
    Semicolon,
    Whitespace,
}

fn split(line: &str, d: Delim) -> Vec<&str> {
    match d {
        Delim::Comma => line.split(',').map(str::trim).collect(),
        Delim::Semicolon => line.split(';').map(str::trim).collect(),
        Delim::Whitespace => line.split_whitespace().collect(),
    }
}

fn columns_from_header(names: &[&str], line: usize) -> Result<Columns, ParseError> {
    let clean: Vec<&str> = names
        .iter()
        .map(|n| n.trim_matches(|c| c == '"' || c == '\'' || c == '/' || c == '#').trim())
        .collect();
    let opts: Vec<Option<&str>> = clean.iter().map(|n| Some(*n)).collect();
    Columns::find(&opts)
        .ok_or_else(|| ParseError::line(line, format!("header `{}` has no x, y and z columns", names.join(" "))))
}

/// Parses text point data. Lines starting with `#` or `//` and blank lines are skipped.
/// Without a header the first three columns are x, y, z.
pub fn parse(bytes: &[u8]) -> Result<PointCloud, ParseError> {
    let text = utf8(bytes)?;
    let mut rows = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#') && !l.starts_with("//"))
        .peekable();
    let Some(&(first_ln, first)) = rows.peek() else {
        return Err(ParseError::whole("no data lines"));
    };
    let delim = if first.contains(',') {
        Delim::Comma
    } else if first.contains(';') {
        Delim::Semicolon
    } else {
        Delim::Whitespace
    };
    let head = split(first, delim);
    let cols = if head.iter().any(|t| t.parse::<f64>().is_err()) {
        rows.next();
        columns_from_header(&head, first_ln)?
    } else {
        Columns::first_three()
    };
    let needed = cols.width();
    let mut cloud = PointCloud {
        points: Vec::with_capacity(text.len() / 16),
        normals: cols.normals.map(|_| Vec::new()),
        intensity: cols.intensity.map(|_| Vec::new()),
        colors: None,
    };
    // Channels are kept as read until every row is seen: their range tells 0..1 from 0..255.
    let mut raw_colors: Option<Vec<[f64; 3]>> = cols.colors.map(|_| Vec::new());
    for (ln, line) in rows {
        let toks = split(line, delim);
        if toks.len() < needed {
            return Err(ParseError::line(
                ln,
                format!("expected at least {needed} columns, found {}", toks.len()),
            ));
        }
        let what = |i: usize| format!("column {}", i + 1);
        let get = |i: usize| number_f32(toks[i], ln, &what(i));
        let get64 = |i: usize| number(toks[i], ln, &what(i));
        cloud
            .points
            .push([get(cols.xyz[0])?, get(cols.xyz[1])?, get(cols.xyz[2])?]);
        if let (Some(n), Some(c)) = (cloud.normals.as_mut(), cols.normals) {
            n.push([get(c[0])?, get(c[1])?, get(c[2])?]);
        }
        if let (Some(v), Some(c)) = (cloud.intensity.as_mut(), cols.intensity) {
            v.push(get(c)?);
        }
        if let (Some(v), Some(c)) = (raw_colors.as_mut(), cols.colors) {
            v.push([get64(c[0])?, get64(c[1])?, get64(c[2])?]);
        }
    }
    if cloud.is_empty() {
        return Err(ParseError::whole("a header but no data lines"));
    }
    cloud.colors = raw_colors.map(|raw| color::from_text_values(&raw));
    Ok(cloud)
}

/// Space-separated text (`.xyz`, `.txt`, `.pts`, `.asc`): x y z, then normals, colours (0..255)
/// and intensity when present, under a header line naming them.
pub fn to_bytes(cloud: &PointCloud) -> Vec<u8> {
    rows(cloud, " ")
}

/// Comma-separated text (`.csv`), with the same columns as [`to_bytes`].
pub fn to_csv(cloud: &PointCloud) -> Vec<u8> {
    rows(cloud, ",")
}

fn header(cloud: &PointCloud) -> Vec<&'static str> {
    let mut names = vec!["x", "y", "z"];
    if cloud.normals.is_some() {
        names.extend(["nx", "ny", "nz"]);
    }
    if cloud.colors.is_some() {
        names.extend(["red", "green", "blue"]);
    }
    if cloud.intensity.is_some() {
        names.push("intensity");
    }
    names
}

fn rows(cloud: &PointCloud, sep: &str) -> Vec<u8> {
    let names = header(cloud);
    let mut out = String::with_capacity(cloud.len() * 12 * names.len());
    if names.len() > 3 {
        out.push_str(&names.join(sep));
        out.push('\n');
    }
    for i in 0..cloud.len() {
        let mut fields: Vec<String> = cloud.points[i].iter().map(f32::to_string).collect();
        if let Some(n) = &cloud.normals {
            fields.extend(n[i].iter().map(f32::to_string));
        }
        if let Some(c) = &cloud.colors {
            fields.extend(c[i].iter().map(u8::to_string));
        }
        if let Some(v) = &cloud.intensity {
            fields.push(v[i].to_string());
        }
        // Writing to a String cannot fail.
        let _ = writeln!(out, "{}", fields.join(sep));
    }
    out.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::tests::full_cloud;

    #[test]
    fn headers_delimiters_and_extra_columns() {
        let c = parse(b"# comment\n1 2 3 9 9\n4\t5\t6\n").unwrap();
        assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        let c = parse(b"id,X,Y,Z,intensity\n7,1,2,3,0.5\n8,4,5,6,0.25\n").unwrap();
        assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(c.intensity, Some(vec![0.5, 0.25]));
        let c = parse(b"x;y;z;nx;ny;nz\n1;2;3;0;0;1\n").unwrap();
        assert_eq!(c.normals, Some(vec![[0.0, 0.0, 1.0]]));
    }

    #[test]
    fn round_trips_space_and_comma_separated() {
        let c = full_cloud();
        let text = to_bytes(&c);
        assert!(text.starts_with(b"x y z nx ny nz red green blue intensity\n"));
        assert_eq!(parse(&text).unwrap(), c);
        let csv = to_csv(&c);
        assert!(csv.starts_with(b"x,y,z,nx,ny,nz,red,green,blue,intensity\n"));
        assert_eq!(parse(&csv).unwrap(), c);
        // Positions only: no header, three numbers a line.
        let bare = PointCloud::from_points(c.points.clone());
        let text = to_bytes(&bare);
        assert!(
            text.starts_with(b"1 -2.5 0.0000003\n"),
            "{}",
            String::from_utf8_lossy(&text)
        );
        assert_eq!(parse(&text).unwrap(), bare);
    }

    #[test]
    fn colour_columns_by_name_and_range() {
        let c = parse(b"x y z r g b\n0 0 0 255 128 0\n").unwrap();
        assert_eq!(c.colors, Some(vec![[255, 128, 0]]));
        // Open3D and CloudCompare write float colours in 0..1.
        let c = parse(b"x,y,z,red,green,blue\n0,0,0,1,0.5,0\n1,1,1,0.25,0,1\n").unwrap();
        assert_eq!(c.colors, Some(vec![[255, 128, 0], [64, 0, 255]]));
        let e = parse(b"x y z r g b\n0 0 0 255 x 0\n").unwrap_err();
        assert!(e.message.contains("column 5"), "{e}");
    }

    #[test]
    fn bad_lines_name_their_line() {
        let e = parse(b"1 2 3\n4 5\n").unwrap_err();
        assert_eq!(e.location, crate::error::Location::Line(2));
        let e = parse(b"1 2 3\n4 5 x6\n").unwrap_err();
        assert!(e.message.contains("x6"), "{e}");
        assert!(parse(b"a,b,c\n1,2,3\n").is_err());
        assert!(parse(b"\n# only\n").is_err());
        assert!(parse(&[0xff, 0xfe, 0x00]).is_err());
    }
}
