//! 3DMatch benchmark files: `gt.log` / `est.log` (a line `i j n` then a 4x4 matrix mapping
//! fragment `j` into fragment `i`), `gt.info` (`i j n` then a 6x6 information matrix) and
//! `gt_overlap.log` (`i,j,overlap` lines), plus whole benchmark folders of scenes.

use std::path::Path;

use super::bytes::{count, number, utf8};
use crate::error::{Error, ParseError};
use crate::transform::Rigid;

#[derive(Debug, Clone, PartialEq)]
pub struct LogEntry {
    pub i: usize,
    pub j: usize,
    pub n_frames: usize,
    /// Maps fragment `j` into fragment `i`.
    pub pose: Rigid,
}

#[derive(Debug, Clone, PartialEq)]
pub struct InfoEntry {
    pub i: usize,
    pub j: usize,
    pub n: usize,
    pub info: [[f64; 6]; 6],
}

#[derive(Debug, Clone, PartialEq)]
pub struct OverlapEntry {
    pub i: usize,
    pub j: usize,
    pub overlap: f64,
}

/// One scene of a benchmark folder.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchmarkScene {
    pub name: String,
    pub gt: Vec<LogEntry>,
    pub info: Vec<InfoEntry>,
    pub overlap: Option<Vec<OverlapEntry>>,
}

fn data_lines(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split_whitespace().collect::<Vec<_>>()))
        .filter(|(_, t)| !t.is_empty())
}

/// A block header `(i, j, n)` and its matrix.
type Block<const R: usize, const C: usize> = (usize, usize, usize, [[f64; C]; R]);

/// Reads blocks of a header `i j n` and `rows` rows of `cols` numbers.
fn blocks<const R: usize, const C: usize>(bytes: &[u8]) -> Result<Vec<Block<R, C>>, ParseError> {
    let text = utf8(bytes)?;
    let mut lines = data_lines(text);
    let mut out = Vec::new();
    while let Some((ln, head)) = lines.next() {
        if head.len() != 3 {
            return Err(ParseError::line(
                ln,
                format!("expected a header `i j n`, found {} values", head.len()),
            ));
        }
        let i = count(head[0], ln, "fragment index i")?;
        let j = count(head[1], ln, "fragment index j")?;
        // est.log writes -1 for the frame count.
        let n = head[2]
            .parse::<i64>()
            .map_err(|_| ParseError::line(ln, format!("`{}` is not an integer", head[2])))?;
        let mut m = [[0.0; C]; R];
        for (r, row) in m.iter_mut().enumerate() {
            let (l, vals) = lines.next().ok_or_else(|| {
                ParseError::line(ln, format!("the block for pair ({i}, {j}) ends after {r} of {R} rows"))
            })?;
            if vals.len() != C {
                return Err(ParseError::line(
                    l,
                    format!("expected {C} numbers in a matrix row, found {}", vals.len()),
                ));
            }
            for (c, v) in vals.iter().enumerate() {
                row[c] = number(v, l, "matrix entry")?;
                if !row[c].is_finite() {
                    return Err(ParseError::line(l, format!("matrix entry `{v}` is not finite")));
                }
            }
        }
        out.push((i, j, n.max(0) as usize, m));
    }
    Ok(out)
}

pub fn parse_log(bytes: &[u8]) -> Result<Vec<LogEntry>, ParseError> {
    Ok(blocks::<4, 4>(bytes)?
        .into_iter()
        .map(|(i, j, n_frames, m)| LogEntry {
            i,
            j,
            n_frames,
            pose: Rigid::from_rows4(&m),
        })
        .collect())
}

pub fn parse_info(bytes: &[u8]) -> Result<Vec<InfoEntry>, ParseError> {
    Ok(blocks::<6, 6>(bytes)?
        .into_iter()
        .map(|(i, j, n, info)| InfoEntry { i, j, n, info })
        .collect())
}

pub fn parse_overlap(bytes: &[u8]) -> Result<Vec<OverlapEntry>, ParseError> {
    let text = utf8(bytes)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(k, l)| {
            let ln = k + 1;
            let t: Vec<&str> = l.split([',', ' ', '\t']).filter(|s| !s.is_empty()).collect();
            if t.len() != 3 {
                return Err(ParseError::line(
                    ln,
                    format!("expected `i,j,overlap`, found {} values", t.len()),
                ));
            }
            Ok(OverlapEntry {
                i: count(t[0], ln, "i")?,
                j: count(t[1], ln, "j")?,
                overlap: number(t[2], ln, "overlap")?,
            })
        })
        .collect()
}

/// Formats entries as a log file (`est.log` uses `n_frames` = -1 by convention when unknown;
/// pass the ground truth's count to mirror it).
pub fn format_log(entries: &[LogEntry]) -> String {
    let mut s = String::new();
    for e in entries {
        s.push_str(&format!("{}\t{}\t{}\n", e.i, e.j, e.n_frames));
        for row in e.pose.to_rows4() {
            let cells: Vec<String> = row.iter().map(|v| format!("{v:.10e}")).collect();
            s.push_str(&cells.join("\t"));
            s.push('\n');
        }
    }
    s
}

/// Writes a log file atomically.
pub fn write_log(path: &Path, entries: &[LogEntry]) -> Result<(), Error> {
    super::atomic::write_atomic(path, format_log(entries).as_bytes())
}

fn read_with<T>(path: &Path, f: fn(&[u8]) -> Result<T, ParseError>) -> Result<T, Error> {
    let bytes = super::read_bytes(path)?;
    f(&bytes).map_err(|e| e.in_file(path))
}

pub fn read_log(path: &Path) -> Result<Vec<LogEntry>, Error> {
    read_with(path, parse_log)
}

/// Reads every scene folder (one holding `gt.log`) of a benchmark, sorted by name.
pub fn read_benchmark(dir: &Path) -> Result<Vec<BenchmarkScene>, Error> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut names: Vec<String> = Vec::new();
    for e in entries {
        let e = e.map_err(|e| Error::io(dir, e))?;
        if e.path().join("gt.log").is_file() {
            names.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    if names.is_empty() {
        return Err(ParseError::whole("no scene folders with a gt.log in this benchmark folder").in_file(dir));
    }
    names.sort();
    names
        .into_iter()
        .map(|name| {
            let sd = dir.join(&name);
            let overlap_path = sd.join("gt_overlap.log");
            Ok(BenchmarkScene {
                gt: read_with(&sd.join("gt.log"), parse_log)?,
                info: read_with(&sd.join("gt.info"), parse_info)?,
                overlap: if overlap_path.is_file() {
                    Some(read_with(&overlap_path, parse_overlap)?)
                } else {
                    None
                },
                name,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_round_trip_and_errors() {
        let e = vec![
            LogEntry {
                i: 0,
                j: 2,
                n_frames: 60,
                pose: Rigid::from_euler_xyz(0.1, 0.2, 0.3).compose(&Rigid::from_translation([1.0, -2.0, 0.5])),
            },
            LogEntry {
                i: 3,
                j: 7,
                n_frames: 0,
                pose: Rigid::identity(),
            },
        ];
        let back = parse_log(format_log(&e).as_bytes()).unwrap();
        assert_eq!(back.len(), 2);
        assert!((back[0].pose.to_matrix4() - e[0].pose.to_matrix4()).norm() < 1e-9);
        assert_eq!((back[1].i, back[1].j), (3, 7));
        let err = parse_log(b"0 1 60\n1 0 0 0\n0 1 0 0\n").unwrap_err();
        assert!(err.message.contains("ends after 2 of 4"), "{err}");
        let err = parse_log(b"0 1 60\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 nan 1\n").unwrap_err();
        assert_eq!(err.location, crate::error::Location::Line(5));
        assert!(parse_log(b"0 1\n").is_err());
        assert_eq!(parse_overlap(b"0,1,0.8017\n0,2,0.4621\n").unwrap()[1].overlap, 0.4621);
        assert!(parse_overlap(b"0,1\n").is_err());
    }
}
