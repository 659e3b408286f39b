//! The crate's error type.

/// What can go wrong while judging or aggregating episodes.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MetricsError {
    /// Aggregation over zero episodes: there is no rate to report (never NaN).
    #[error("no episode records to aggregate: run at least one episode")]
    NoEpisodes,
    /// Two runs compared episode by episode do not hold the same episodes.
    #[error("cannot pair the two runs' episodes: {0}")]
    Unpaired(String),
    /// A table could not be serialised.
    #[error("cannot serialise the results: {0}")]
    Json(#[from] serde_json::Error),
}

/// The crate's result alias.
pub type Result<T, E = MetricsError> = std::result::Result<T, E>;
