//! The one error type of `raycast`.

/// Everything that can go wrong in `raycast`.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum RaycastError {
    /// A caller-supplied argument is invalid; `name` is the argument's name.
    #[error("invalid argument `{name}`: {reason}")]
    InvalidArgument { name: &'static str, reason: String },
}

/// Result alias for `raycast`.
pub type Result<T> = std::result::Result<T, RaycastError>;
