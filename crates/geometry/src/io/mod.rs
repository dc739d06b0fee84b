//! Readers and writers for the formats datasets and users bring. Each reader parses a byte
//! buffer into a typed result or a [`ParseError`] naming the line or byte offset; the
//! path-taking wrappers attach the file name. [`write_cloud`] writes the format a file's name
//! says, so a user who asks for `aligned.pcd` gets a PCD, with the input's attributes.

pub mod atomic;
mod bytes;
mod color;
mod columns;
pub mod depth;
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
    /// OFF mesh, read as [`off::MESH_SAMPLES`] area-weighted samples of its surface with their
    /// face normals (fixed seed, so always the same points); a mesh without faces is its
    /// vertices.
    Off,
    /// 16-bit grayscale PNG of depth readings, back-projected through the camera file beside
    /// it ([`depth::Camera::for_frame`]).
    Depth,
}

impl Format {
    pub const ALL: [Format; 8] = [
        Format::Ply,
        Format::Pcd,
        Format::Text,
        Format::KittiBin,
        Format::Npy,
        Format::Pth,
        Format::Off,
        Format::Depth,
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
            Format::Depth => "png",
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
            "png" => Format::Depth,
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
                "depth" => Some(Format::Depth),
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
        Format::Off => off::parse_cloud(bytes),
        Format::Depth => Err(ParseError::whole(
            "a depth image is read from a file, beside its camera file (depth::parse with a Camera in memory)",
        )),
    }
}

/// Reads a point cloud, by extension unless `format` is given.
pub fn read_cloud(path: &Path, format: Option<Format>) -> Result<PointCloud, Error> {
    let format = resolve_format(path, format)?;
    let bytes = read_bytes(path)?;
    if format == Format::Depth {
        let (camera, _) = depth::Camera::for_frame(path)?;
        return depth::parse(&bytes, &camera).map_err(|e| e.in_file(path));
    }
    parse_cloud(&bytes, format).map_err(|e| e.in_file(path))
}

/// The extensions [`write_cloud`] writes, lower case.
pub const WRITABLE_EXTENSIONS: [&str; 8] = ["ply", "pcd", "xyz", "xyzn", "txt", "pts", "asc", "csv"];

/// The encoder for a file name: binary PLY, binary PCD, comma-separated text for `.csv`,
/// space-separated text for the other text extensions.
fn encoder_for(path: &Path) -> Result<fn(&PointCloud) -> Vec<u8>, Error> {
    let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    Ok(match ext.as_deref() {
        Some("ply") => ply::to_bytes,
        Some("pcd") => pcd::to_bytes,
        Some("csv") => text::to_csv,
        Some("xyz" | "xyzn" | "txt" | "pts" | "asc") => text::to_bytes,
        other => {
            let why = match other {
                Some(ext) => format!("point clouds cannot be written as `.{ext}`"),
                None => "the name has no extension to choose the format by".to_string(),
            };
            let known = WRITABLE_EXTENSIONS.map(|e| format!(".{e}")).join(", ");
            return Err(Error::Invalid(format!(
                "{}: {why}; name the file with one of {known}",
                path.display()
            )));
        }
    })
}

/// Whether [`write_cloud`] can write to this name and place: lets a command refuse a bad
/// output before hours of work, with the message the write would give.
pub fn check_writable(path: &Path) -> Result<(), Error> {
    encoder_for(path)?;
    atomic::check_can_write(path)
}

/// Writes a point cloud in the format its extension names ([`WRITABLE_EXTENSIONS`]), with its
/// normals, colours and intensity, atomically (a crash never leaves half a file). Any other
/// extension, or none, is an error naming the path, and nothing is written.
pub fn write_cloud(path: &Path, cloud: &PointCloud) -> Result<(), Error> {
    let encode = encoder_for(path)?;
    atomic::write_atomic(path, &encode(cloud))
}

/// The explicit format, or the one the extension implies.
pub fn resolve_format(path: &Path, format: Option<Format>) -> Result<Format, Error> {
    format.or_else(|| Format::from_path(path)).ok_or_else(|| {
        ParseError::whole(
            "cannot tell the format from the extension; pass --format (ply, pcd, xyz, bin, npy, pth, off, png)",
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

    #[test]
    fn every_writable_extension_reads_back_exactly() {
        let dir = std::env::temp_dir().join(format!("superreg-write-cloud-{}", std::process::id()));
        let full = full_cloud();
        let positions = PointCloud::from_points(full.points.clone());
        for ext in WRITABLE_EXTENSIONS {
            for cloud in [&full, &positions] {
                let path = dir.join(format!("out.{ext}"));
                write_cloud(&path, cloud).unwrap();
                let back = read_cloud(&path, None).unwrap();
                assert_eq!(&back, cloud, ".{ext}");
            }
        }
        let upper = dir.join("OUT.PCD");
        check_writable(&upper).unwrap();
        write_cloud(&upper, &full).unwrap();
        assert!(std::fs::read(&upper).unwrap().starts_with(b"# .PCD v0.7"));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn unwritable_names_are_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("superreg-refuse-{}", std::process::id()));
        for name in ["x.jpg", "x"] {
            let path = dir.join(name);
            let e = write_cloud(&path, &full_cloud()).unwrap_err().to_string();
            assert!(e.contains(&path.display().to_string()), "{e}");
            assert!(e.contains(".ply, .pcd, .xyz"), "{e}");
            assert_eq!(e.contains("`.jpg`"), name == "x.jpg", "{e}");
            assert!(!path.exists());
            assert_eq!(check_writable(&path).unwrap_err().to_string(), e);
        }
    }

    #[test]
    fn off_reads_as_a_surface_sample() {
        let c = parse_cloud(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", Format::Off).unwrap();
        assert_eq!(c.len(), off::MESH_SAMPLES);
        assert!(c.normals.unwrap().iter().all(|n| *n == [0.0, 0.0, 1.0]));
    }
}
