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
    /// A line of a JSON-lines file (records, trajectories) is not what it should be.
    #[error("{}:{line}: {message}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The parser's message.
        message: String,
    },
    /// A shared file (lock, identity, episode list) could not be used.
    #[error(transparent)]
    Dataset(#[from] ddn_dataset::DatasetError),
    /// A privileged baseline was run without the oracle facts it needs.
    #[error(
        "the {0} agent is a privileged baseline and needs the oracle facts, but the runner gave none (it gives them only to agents whose `privileged()` is true)"
    )]
    NoOracle(&'static str),
    /// One episode failed in the simulator or the agent.
    #[error("episode {episode} (seed {seed}) failed: {source}")]
    Episode {
        /// The episode id.
        episode: String,
        /// The evaluation seed.
        seed: u64,
        /// What failed.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A records file holds the same (seed, episode) twice.
    #[error(
        "{}:{line}: a second record for episode {episode} seed {seed} (the first is on line {first}); two runs wrote this folder at once, or a line was copied: remove one, or start a new folder",
        path.display()
    )]
    DuplicateRecord {
        /// The file.
        path: PathBuf,
        /// 1-based line of the second record.
        line: usize,
        /// 1-based line of the first.
        first: usize,
        /// The episode.
        episode: String,
        /// The seed.
        seed: u64,
    },
    /// The episode lists could not be made or used.
    #[error("{0}")]
    Episodes(String),
    /// A learned model (perception, attribute module, policy) failed or was given inputs
    /// it cannot use.
    #[error("{0}")]
    Model(String),
    /// Aggregation failed.
    #[error(transparent)]
    Metrics(#[from] ddn_metrics::MetricsError),
}

/// The crate's result alias.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;

impl From<ddn_attribute::AttributeError> for PolicyError {
    fn from(e: ddn_attribute::AttributeError) -> Self {
        PolicyError::Model(e.to_string())
    }
}

impl From<ddn_grounding::GroundingError> for PolicyError {
    fn from(e: ddn_grounding::GroundingError) -> Self {
        PolicyError::Model(e.to_string())
    }
}

impl From<candle_core::Error> for PolicyError {
    fn from(e: candle_core::Error) -> Self {
        PolicyError::Model(e.to_string())
    }
}
