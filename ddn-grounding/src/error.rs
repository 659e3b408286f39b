//! The crate's error type.

/// What can go wrong in perception and grounding.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GroundingError {
    /// An image that cannot be used: empty, or its buffer does not match its size.
    #[error("image: {0}")]
    Image(String),
    /// A tensor operation or a model file failed.
    #[error(transparent)]
    Model(#[from] ddn_attribute::AttributeError),
    /// A tensor operation failed.
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    /// Selector inputs whose parts disagree (proposals, scores, attribute features).
    #[error("selector input: {0}")]
    Input(String),
    /// A checkpoint that cannot be used (another run's, damaged, unreadable).
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A setting out of range, naming the setting, the value and what is valid.
    #[error("invalid {field} = {value}: expected {expected}")]
    InvalidConfig {
        /// The setting.
        field: &'static str,
        /// Its value.
        value: String,
        /// What would be valid.
        expected: &'static str,
    },
}

impl GroundingError {
    /// [`GroundingError::InvalidConfig`] as an `Err`, for the `validate` methods.
    pub(crate) fn invalid<T>(
        field: &'static str,
        value: String,
        expected: &'static str,
    ) -> Result<T> {
        Err(GroundingError::InvalidConfig {
            field,
            value,
            expected,
        })
    }
}

/// The crate's result alias.
pub type Result<T, E = GroundingError> = std::result::Result<T, E>;
