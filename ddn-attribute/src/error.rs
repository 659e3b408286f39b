//! The crate's error type.

use std::path::PathBuf;

/// What can go wrong while encoding.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AttributeError {
    /// Model files are missing.
    #[error("{}: {what} not found; run `ddn models fetch` (or scripts/fetch-models.sh in a checkout) to fetch all-MiniLM-L6-v2 (or point at a folder with config.json, tokenizer.json and model.safetensors)", dir.display())]
    MissingModel {
        /// The folder looked in.
        dir: PathBuf,
        /// The missing file.
        what: &'static str,
    },
    /// A model file could not be read or parsed.
    #[error("{}: {message}", path.display())]
    BadModel {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A configuration value outside its valid range.
    #[error("invalid {field} = {value}: expected {expected}")]
    InvalidConfig {
        /// The field.
        field: &'static str,
        /// Its value.
        value: String,
        /// What would be valid.
        expected: &'static str,
    },
    /// A checkpoint or run folder that cannot be used.
    #[error("{}: {message}", path.display())]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A checkpoint whose contents no longer match the checksum it was written with.
    #[error("{}: damaged file: its contents hash to {found}, but it was written with checksum {expected}; restore it from a copy, or retrain into a new --out folder", path.display())]
    Checksum {
        /// The file.
        path: PathBuf,
        /// The checksum stored in the file.
        expected: String,
        /// The checksum of what the file holds now.
        found: String,
    },
    /// Parts that do not fit together (an encoder and a cache of different dimensions).
    #[error("{0}")]
    Mismatch(String),
    /// The tokenizer failed.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// The crate's result alias.
pub type Result<T, E = AttributeError> = std::result::Result<T, E>;
