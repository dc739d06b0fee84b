//! Typed errors: every failure names the file, where in it, and what was expected.

use std::fmt;
use std::path::{Path, PathBuf};

/// Where in a file a problem was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// 1-based line of a text file (or of a text header).
    Line(usize),
    /// Byte offset into a binary file.
    Offset(u64),
    /// A named header field or key.
    Field(String),
    /// The file as a whole (e.g. its size).
    Whole,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(n) => write!(f, "line {n}"),
            Location::Offset(o) => write!(f, "byte offset {o}"),
            Location::Field(k) => write!(f, "field `{k}`"),
            Location::Whole => write!(f, "whole file"),
        }
    }
}

/// A parse failure inside a byte buffer, before the file name is known.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParseError {
    pub location: Location,
    pub message: String,
}

impl ParseError {
    pub fn new(location: Location, message: impl Into<String>) -> Self {
        Self {
            location,
            message: message.into(),
        }
    }
    pub fn line(line: usize, message: impl Into<String>) -> Self {
        Self::new(Location::Line(line), message)
    }
    pub fn offset(offset: usize, message: impl Into<String>) -> Self {
        Self::new(Location::Offset(offset as u64), message)
    }
    pub fn field(field: &str, message: impl Into<String>) -> Self {
        Self::new(Location::Field(field.to_string()), message)
    }
    pub fn whole(message: impl Into<String>) -> Self {
        Self::new(Location::Whole, message)
    }
    /// Attaches the file this error was found in.
    pub fn in_file(self, path: &Path) -> Error {
        Error::Format {
            path: path.to_path_buf(),
            location: self.location,
            message: self.message,
        }
    }
}

impl fmt::Display for ParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.location, self.message)
    }
}

impl std::error::Error for ParseError {}

/// Errors of the geometry crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {location}: {message}", path.display())]
    Format {
        path: PathBuf,
        location: Location,
        message: String,
    },
    /// Input that is well formed but unusable (e.g. too few points for a solver).
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
