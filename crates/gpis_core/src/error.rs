//! The one error type of `gpis_core`.

/// Everything that can go wrong in `gpis_core`.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum GpisError {
    /// A caller-supplied argument is invalid; `name` is the argument's name.
    #[error("invalid argument `{name}`: {reason}")]
    InvalidArgument { name: &'static str, reason: String },
    /// The covariance matrix stayed non-positive-definite after jitter escalation.
    #[error("matrix not positive definite after adding jitter up to {max_jitter:e}")]
    NotPositiveDefinite { max_jitter: f64 },
}

/// Result alias for `gpis_core`.
pub type Result<T> = std::result::Result<T, GpisError>;
