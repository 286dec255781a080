//! The library's error type: every failure a user can cause (bad input, impossible geometry, no adapter)
//! is a value here, never a panic. The CLI wraps these in `anyhow` context.

use std::path::PathBuf;

/// Where in an input file something went wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// 1-based line of a text log.
    Line(u64),
    /// Byte offset into a binary file (or into the decompressed stream of a `.gz`).
    Offset(u64),
    /// 1-based index of a message in a bag (in the order the bag stores them).
    Message(u64),
    /// No finer position is known (e.g. the file could not be opened).
    File,
}

impl Location {
    /// `": line 12"` and the like after a file name; nothing for [`Location::File`].
    fn suffix(&self) -> String {
        match self {
            Location::File => String::new(),
            l => format!(": {l}"),
        }
    }
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Location::Line(l) => write!(f, "line {l}"),
            Location::Offset(o) => write!(f, "byte offset {o}"),
            Location::Message(m) => write!(f, "message {m}"),
            Location::File => write!(f, "file"),
        }
    }
}

/// All errors of the fieldmap library.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An input file is malformed: names the file, the line or byte offset, and the problem.
    #[error("{}{}: {message}", path.display(), location.suffix())]
    Parse {
        /// The offending file.
        path: PathBuf,
        /// Line (text logs) or byte offset (binary logs).
        location: Location,
        /// What is wrong, in words.
        message: String,
    },
    /// An I/O error on a named file.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file being read or written.
        path: PathBuf,
        /// The underlying error. Not a `source()`: the message already holds its text, and an
        /// error chain printed in full (`{:#}`) would repeat it.
        error: std::io::Error,
    },
    /// A grid that cannot be built (zero or absurd size, non-finite bounds, too much memory).
    #[error("invalid grid: {0}")]
    Grid(String),
    /// A parameter out of its domain.
    #[error("invalid parameter: {0}")]
    Param(String),
    /// No GPU adapter could be found or the device could not be created.
    #[error("no usable GPU adapter: {0}")]
    NoAdapter(String),
    /// A wgpu failure after the device existed (validation, buffer mapping, device lost).
    #[error("GPU error: {0}")]
    Gpu(String),
    /// A tile job that needs another wave of its tiles before it can merge (an iterative
    /// method's next round): not a failure; the binary exits with 75 (EX_TEMPFAIL).
    #[error("not finished: {0}")]
    Pending(String),
    /// Two maps compared unequal (`compare`): not a failure of the run; the binary exits with 1,
    /// as `cmp` does.
    #[error("maps differ: {0}")]
    Differ(String),
}

impl Error {
    /// A parse error at a location of a file.
    pub fn parse(path: impl Into<PathBuf>, location: Location, message: impl Into<String>) -> Self {
        Error::Parse {
            path: path.into(),
            location,
            message: message.into(),
        }
    }
    /// An I/O error on a file.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            error: source,
        }
    }
}

/// The library's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
