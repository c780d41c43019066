//! The one place where core-crate errors become Python exceptions.
//!
//! Bad arguments become `ValueError` naming the argument; numerical failures become
//! `ArithmeticError` (a `LinAlgError`-like failure the caller can catch).

use pyo3::exceptions::{PyArithmeticError, PyValueError};
use pyo3::PyErr;

/// Convert a `gpis_core` error into a Python exception.
pub fn gpis_err(e: gpis_core::GpisError) -> PyErr {
    use gpis_core::GpisError as E;
    match e {
        E::InvalidArgument { .. } => PyValueError::new_err(e.to_string()),
        E::NotPositiveDefinite { .. } => PyArithmeticError::new_err(e.to_string()),
    }
}

/// Convert a `raycast` error into a Python exception.
pub fn raycast_err(e: raycast::RaycastError) -> PyErr {
    use raycast::RaycastError as E;
    match e {
        E::InvalidArgument { .. } | E::LengthMismatch { .. } => {
            PyValueError::new_err(e.to_string())
        }
    }
}

/// Convert a `fusion` error into a Python exception (all are caller mistakes or the memory
/// bound, which is a bad `bounds`/`voxel_size` for the configured `max_volume_bytes`).
pub fn fusion_err(e: fusion::FusionError) -> PyErr {
    use fusion::FusionError as E;
    match e {
        E::InvalidArgument { .. } | E::VolumeTooLarge { .. } => {
            PyValueError::new_err(e.to_string())
        }
    }
}

/// Convert a `plan_core` error into a Python exception (all are caller mistakes).
pub fn plan_err(e: plan_core::PlanError) -> PyErr {
    use plan_core::PlanError as E;
    match e {
        E::InvalidArgument { .. } => PyValueError::new_err(e.to_string()),
    }
}
