//! Array helpers shared by the bindings: borrow a C-contiguous numpy array as a slice, check a
//! 2-D array's column count, and return a flat `Vec` as an `(n, cols)` array. Errors name the
//! argument (`ValueError`).

use numpy::{PyArray1, PyArray2, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// The array's data, or a `ValueError` naming `name` unless it is C-contiguous.
pub(crate) fn slice<'a, T: numpy::Element, D: numpy::ndarray::Dimension>(
    a: &'a numpy::PyReadonlyArray<'_, T, D>,
    name: &str,
) -> PyResult<&'a [T]> {
    a.as_slice().map_err(|_| {
        PyValueError::new_err(format!(
            "invalid argument `{name}`: array must be C-contiguous"
        ))
    })
}

/// `ValueError` naming `name` unless the 2-D `shape` is `(n, cols)`.
pub(crate) fn check_cols(shape: &[usize], cols: usize, name: &str) -> PyResult<()> {
    if shape.len() != 2 || shape[1] != cols {
        return Err(PyValueError::new_err(format!(
            "invalid argument `{name}`: expected shape (n, {cols}), got {shape:?}"
        )));
    }
    Ok(())
}

/// `ValueError` naming `name` unless `shape` is exactly `expected`.
pub(crate) fn check_shape(shape: &[usize], expected: &[usize], name: &str) -> PyResult<()> {
    if shape != expected {
        return Err(PyValueError::new_err(format!(
            "invalid argument `{name}`: expected shape {expected:?}, got {shape:?}"
        )));
    }
    Ok(())
}

/// `v` (row-major, `cols` per row) as an `(n, cols)` array; `cols == 0` gives `(0, 0)`.
pub(crate) fn mat<'py>(
    py: Python<'py>,
    v: Vec<f64>,
    cols: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let n = v.len().checked_div(cols).unwrap_or(0);
    PyArray1::from_vec(py, v).reshape([n, cols])
}
