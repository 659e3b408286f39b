//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong while parsing, loading, validating or writing a dataset.
///
/// Errors that come from a file carry its path and, where the offending text can be found,
/// the 1-based line and column.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// A name that is not one of the 109 object types.
    #[error("unknown object type {name:?}{}", did_you_mean(suggestions))]
    UnknownObjectType {
        /// The name as given.
        name: String,
        /// The nearest valid names, best first (may be empty).
        suggestions: Vec<&'static str>,
    },

    /// An unknown object type inside a dataset file.
    #[error("{}:{line}:{column}: {context} names unknown object type {name:?}{}", path.display(), did_you_mean(suggestions))]
    UnknownObjectInFile {
        /// The file.
        path: PathBuf,
        /// 1-based line of the name (0 when it could not be found).
        line: usize,
        /// 1-based column of the name.
        column: usize,
        /// Where the name sits, e.g. `demand "I am thirsty."`.
        context: String,
        /// The name as written.
        name: String,
        /// The nearest valid names.
        suggestions: Vec<&'static str>,
    },

    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },

    /// A run folder is held by another process.
    #[error(
        "{} is in use by another ddn process ({holder}); wait for it to finish, or use another folder",
        dir.display()
    )]
    Locked {
        /// The folder.
        dir: PathBuf,
        /// Who holds it, as the holder wrote it (pid, command, start time).
        holder: String,
    },

    /// A run folder was written by a run with other settings.
    #[error(
        "{}: this folder was written with {field} = {was}, this run has {field} = {now}; rerun with the same settings or use another folder",
        path.display()
    )]
    IdentityMismatch {
        /// The identity file.
        path: PathBuf,
        /// The first field that differs.
        field: String,
        /// Its value in the folder.
        was: String,
        /// Its value in this run.
        now: String,
    },

    /// A file is not valid JSON, or not of the expected shape.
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

    /// Two files (or two parts of one) contradict each other.
    #[error("{}:{line}: {message}", path.display())]
    Inconsistent {
        /// The file where the contradiction shows.
        path: PathBuf,
        /// 1-based line of the offending entry (0 when it is about the whole file).
        line: usize,
        /// What contradicts what.
        message: String,
    },

    /// A file of the official layout that lists no demand: an empty dataset or an empty
    /// split, which would load as a dataset nothing can be trained or tested on.
    #[error("{}: {message}", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
        /// What is empty and what is needed.
        message: String,
    },

    /// The same demand is in two splits that must be disjoint.
    #[error(
        "demand {demand:?} is in both the {first} and the {second} split; they must be disjoint"
    )]
    SplitOverlap {
        /// The demand.
        demand: String,
        /// One split.
        first: &'static str,
        /// The other split.
        second: &'static str,
    },

    /// A split names a demand the dataset does not have.
    #[error("the {split} split names demand {demand:?}, which has no world-grounding entry")]
    UnknownDemand {
        /// The split.
        split: &'static str,
        /// The demand.
        demand: String,
    },

    /// Requested split sizes do not fit the dataset.
    #[error("split sizes {requested} exceed the {available} demands available")]
    SplitTooLarge {
        /// Sum of the requested sizes.
        requested: usize,
        /// Demands in the dataset.
        available: usize,
    },

    /// A dataset that breaks a rule of the format (empty demand, empty object list, …).
    #[error("{0}")]
    Invalid(String),
}

fn did_you_mean(suggestions: &[&str]) -> String {
    if suggestions.is_empty() {
        "; see ObjectType::ALL for the 109 valid names".to_owned()
    } else {
        format!("; did you mean {}?", suggestions.join(", "))
    }
}

/// The crate's result alias.
pub type Result<T, E = DatasetError> = std::result::Result<T, E>;
