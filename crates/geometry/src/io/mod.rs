//! Readers and writers for the formats datasets and users bring. Each reader parses a byte
//! buffer into a typed result or a [`ParseError`] naming the line or byte offset; the
//! path-taking wrappers attach the file name.

pub mod atomic;
mod bytes;
mod color;
mod columns;
pub mod kitti;
pub mod lzf;
pub mod npy;
pub mod off;
pub mod pcd;
pub mod pickle;
pub mod pickler;
pub mod ply;
pub mod text;
pub mod threedmatch;
pub mod torch;

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use crate::cloud::PointCloud;
use crate::error::{Error, ParseError};

/// The point cloud formats, chosen by extension or named with `--format`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Format {
    Ply,
    Pcd,
    /// Whitespace, comma or semicolon separated text (`.xyz`, `.txt`, `.pts`, `.csv`).
    Text,
    /// KITTI Velodyne `.bin`: float32 `x y z reflectance` records.
    KittiBin,
    Npy,
    /// Legacy `torch.save` stream of a numpy array (3DMatch fragments).
    Pth,
    /// OFF mesh; its vertices are the points.
    Off,
}

impl Format {
    pub const ALL: [Format; 7] = [
        Format::Ply,
        Format::Pcd,
        Format::Text,
        Format::KittiBin,
        Format::Npy,
        Format::Pth,
        Format::Off,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Format::Ply => "ply",
            Format::Pcd => "pcd",
            Format::Text => "xyz",
            Format::KittiBin => "bin",
            Format::Npy => "npy",
            Format::Pth => "pth",
            Format::Off => "off",
        }
    }

    /// The format a file's extension implies.
    pub fn from_path(path: &Path) -> Option<Format> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Some(match ext.as_str() {
            "ply" => Format::Ply,
            "pcd" => Format::Pcd,
            "xyz" | "xyzn" | "txt" | "pts" | "csv" | "asc" => Format::Text,
            "bin" => Format::KittiBin,
            "npy" => Format::Npy,
            "pth" | "pt" => Format::Pth,
            "off" => Format::Off,
            _ => return None,
        })
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.to_ascii_lowercase();
        Format::ALL
            .into_iter()
            .find(|f| f.name() == lower)
            .or(match lower.as_str() {
                "csv" | "txt" | "text" => Some(Format::Text),
                "kitti" => Some(Format::KittiBin),
                "torch" => Some(Format::Pth),
                _ => None,
            })
            .ok_or_else(|| {
                let names: Vec<&str> = Format::ALL.iter().map(|f| f.name()).collect();
                format!("unknown format `{s}`; expected one of {}", names.join(", "))
            })
    }
}

/// Reads a whole file, naming it in the error.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>, Error> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Parses a point cloud held in memory.
pub fn parse_cloud(bytes: &[u8], format: Format) -> Result<PointCloud, ParseError> {
    match format {
        Format::Ply => ply::parse(bytes),
        Format::Pcd => pcd::parse(bytes),
        Format::Text => text::parse(bytes),
        Format::KittiBin => kitti::parse(bytes),
        Format::Npy => npy::parse_cloud(bytes),
        Format::Pth => torch::parse_cloud(bytes),
        Format::Off => off::parse(bytes).map(|m| PointCloud::from_points(m.vertices)),
    }
}

/// Reads a point cloud, by extension unless `format` is given.
pub fn read_cloud(path: &Path, format: Option<Format>) -> Result<PointCloud, Error> {
    let format = resolve_format(path, format)?;
    let bytes = read_bytes(path)?;
    parse_cloud(&bytes, format).map_err(|e| e.in_file(path))
}

/// The explicit format, or the one the extension implies.
pub fn resolve_format(path: &Path, format: Option<Format>) -> Result<Format, Error> {
    format.or_else(|| Format::from_path(path)).ok_or_else(|| {
        ParseError::whole(
            "cannot tell the format from the extension; pass --format (ply, pcd, xyz, bin, npy, pth, off)",
        )
        .in_file(path)
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn formats_by_extension_and_name() {
        assert_eq!(Format::from_path(Path::new("a/b.PLY")), Some(Format::Ply));
        assert_eq!(Format::from_path(Path::new("cloud_bin_0.pth")), Some(Format::Pth));
        assert_eq!(Format::from_path(Path::new("x.csv")), Some(Format::Text));
        assert_eq!(Format::from_path(Path::new("x")), None);
        assert_eq!("kitti".parse::<Format>(), Ok(Format::KittiBin));
        assert!("las".parse::<Format>().unwrap_err().contains("unknown format `las`"));
        let e = read_cloud(Path::new("/nonexistent/file.abc"), None).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/file.abc"), "{e}");
    }

    /// A cloud with every attribute, in values that are hard to write exactly (tiny, huge,
    /// repeating fractions), shared by the writers' round-trip tests.
    pub(crate) fn full_cloud() -> PointCloud {
        PointCloud {
            points: vec![[1.0, -2.5, 3.0e-7], [0.1, f32::MAX, 1.0 / 3.0], [-1.0e6, 7.25, 0.2]],
            normals: Some(vec![[0.0, 0.0, 1.0], [0.6, 0.8, 0.0], [-1.0, 0.0, 0.0]]),
            intensity: Some(vec![0.5, 1.0e-3, 4095.0]),
            colors: Some(vec![[255, 0, 17], [1, 128, 254], [0, 0, 0]]),
        }
    }
}
