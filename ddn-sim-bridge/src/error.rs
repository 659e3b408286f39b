//! The crate's error type.

use std::path::PathBuf;

/// What can go wrong while loading or generating a house or running the simulator.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A house file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A house file (or text) larger than [`crate::limits::MAX_HOUSE_FILE_BYTES`], refused
    /// before it is parsed.
    #[error(
        "{}: {bytes} bytes is more than a house file may have ({limit} bytes; real ProcTHOR houses are under 1 MB)",
        path.display()
    )]
    FileTooLarge {
        /// The file.
        path: PathBuf,
        /// Its size (for a file that is not a regular file, the bytes read before giving up).
        bytes: u64,
        /// The limit.
        limit: u64,
    },
    /// A house file is not valid JSON or not of the ProcTHOR shape.
    #[error("{}:{line}:{column}: {message}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// 1-based line (0 when unknown).
        line: usize,
        /// 1-based column (0 when unknown).
        column: usize,
        /// What the parser expected.
        message: String,
    },
    /// A house that breaks a geometric rule, naming the element (`rooms[2].floorPolygon`).
    #[error("{origin}: {element}: {message}")]
    InvalidHouse {
        /// The file, or `generated(seed)`.
        origin: String,
        /// The offending element, as a JSON path or an id.
        element: String,
        /// What is wrong and what would be valid.
        message: String,
    },
    /// A pose that is not on reachable floor.
    #[error("pose {pose} is not on reachable floor of house {house}")]
    UnreachablePose {
        /// The pose, formatted.
        pose: String,
        /// The house's name.
        house: String,
    },
    /// `step` before `reset`, or after the episode ended.
    #[error("{0}")]
    Lifecycle(&'static str),
    /// A configuration value out of range.
    #[error("invalid configuration: {0}")]
    Config(String),
}

/// The crate's result alias.
pub type Result<T, E = SimError> = std::result::Result<T, E>;
