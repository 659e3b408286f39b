//! The crate's error type.

use std::path::PathBuf;

/// What can go wrong while running agents.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// The simulator failed.
    #[error(transparent)]
    Sim(#[from] ddn_sim_bridge::SimError),
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A line of a records file is not a record.
    #[error("{}:{line}: not an episode record: {message}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The parser's message.
        message: String,
    },
    /// The episode lists could not be made or used.
    #[error("{0}")]
    Episodes(String),
    /// Aggregation failed.
    #[error(transparent)]
    Metrics(#[from] ddn_metrics::MetricsError),
}

/// The crate's result alias.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
