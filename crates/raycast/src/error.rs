//! The one error type of `raycast`.

/// Everything that can go wrong in `raycast`.
///
/// Every variant is a caller mistake that the Python bindings map to `ValueError`; the message
/// always names the offending argument. Degenerate triangles are not errors: they are skipped
/// (see [`crate::TriMesh::n_degenerate`]).
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum RaycastError {
    /// A caller-supplied argument is invalid; `name` is the argument's name.
    #[error("invalid argument `{name}`: {reason}")]
    InvalidArgument { name: &'static str, reason: String },
    /// Two arguments that must have matching lengths do not.
    #[error("argument `{name}` has length {got}, expected {expected} (to match `{other}`)")]
    LengthMismatch {
        name: &'static str,
        other: &'static str,
        got: usize,
        expected: usize,
    },
}

impl RaycastError {
    pub(crate) fn invalid(name: &'static str, reason: impl Into<String>) -> Self {
        RaycastError::InvalidArgument {
            name,
            reason: reason.into(),
        }
    }
}

/// Result alias for `raycast`.
pub type Result<T> = std::result::Result<T, RaycastError>;
