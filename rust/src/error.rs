//! The crate's single error type. Every message names the file it concerns,
//! so that what reaches the user (through the C ABI or Mitsuba's log) is
//! actionable on its own.

use std::fmt;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Eq)]
/// What kind of failure an `Error` is (each maps to one C ABI result code).
pub enum ErrorKind {
    /// The file could not be opened or mapped.
    Io,
    /// The file is not a well-formed TensorFile.
    Format,
    /// The file is a TensorFile but not a valid pBRDF table.
    Table,
    /// A caller passed an invalid argument.
    Argument,
    /// The file changed on disk (truncated, rewritten) after it was loaded.
    Changed,
}

#[derive(Debug, Clone)]
/// An error with the file it concerns (if any) and what went wrong.
pub struct Error {
    /// What kind of failure.
    pub kind: ErrorKind,
    /// The file concerned, if any.
    pub path: Option<PathBuf>,
    /// What went wrong, for the user.
    pub message: String,
}

impl Error {
    /// An error of `kind`, about `path` when there is one.
    pub fn new(kind: ErrorKind, path: Option<&Path>, message: impl Into<String>) -> Self {
        Error { kind, path: path.map(Path::to_path_buf), message: message.into() }
    }
    /// The file is not a well-formed TensorFile.
    pub fn format(path: &Path, message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Format, Some(path), message)
    }
    /// The file is a TensorFile but not a valid table.
    pub fn table(path: &Path, message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Table, Some(path), message)
    }
    /// An I/O error reading `path`.
    pub fn io(path: &Path, e: &std::io::Error) -> Self {
        Self::new(ErrorKind::Io, Some(path), e.to_string())
    }
    /// A caller passed an invalid argument.
    pub fn argument(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Argument, None, message)
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.path {
            Some(p) => write!(f, "{}: {}", p.display(), self.message),
            None => f.write_str(&self.message),
        }
    }
}

impl std::error::Error for Error {}

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;
