//! The one error type of `gpis_core`.

/// Everything that can go wrong in `gpis_core`.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum GpisError {
    /// A caller-supplied argument is invalid; `name` is the argument's name.
    #[error("invalid argument `{name}`: {reason}")]
    InvalidArgument { name: &'static str, reason: String },
    /// The covariance matrix stayed non-positive-definite after jitter escalation. The remedy is
    /// a larger likelihood noise variance (`noise`), which is added to the kernel matrix's
    /// diagonal; the message says so.
    #[error(
        "covariance matrix not positive definite even after adding jitter up to {max_jitter:e} \
         to its diagonal: raise `noise` (the GPIS likelihood noise variance)"
    )]
    NotPositiveDefinite { max_jitter: f64 },
}

/// Result alias for `gpis_core`.
pub type Result<T> = std::result::Result<T, GpisError>;
