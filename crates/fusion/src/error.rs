//! The one error type of `fusion`.

/// Everything that can go wrong in `fusion`.
///
/// ICP not converging is not an error: it is an [`crate::IcpStatus`] the tracker acts on. Errors
/// are caller mistakes (mapped to `ValueError` by the bindings) and the memory bound.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum FusionError {
    /// A caller-supplied argument is invalid; `name` is the argument's name.
    #[error("invalid argument `{name}`: {reason}")]
    InvalidArgument { name: &'static str, reason: String },
    /// The requested dense volume would need more memory than the configured bound allows.
    #[error(
        "TSDF volume of {dims:?} voxels would need {bytes} bytes, over the limit \
         `{setting}` = {limit} bytes (raise it, enlarge the voxel or shrink the box)"
    )]
    VolumeTooLarge {
        dims: [usize; 3],
        bytes: u128,
        limit: u64,
        setting: &'static str,
    },
}

impl FusionError {
    pub(crate) fn invalid(name: &'static str, reason: impl Into<String>) -> Self {
        FusionError::InvalidArgument {
            name,
            reason: reason.into(),
        }
    }
}

/// Result alias for `fusion`.
pub type Result<T> = std::result::Result<T, FusionError>;
