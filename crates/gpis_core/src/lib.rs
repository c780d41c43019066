//! Exact Gaussian process implicit surfaces (GPIS), pure Rust.
//!
//! No pyo3 here: the Python bindings live in the root crate (`src/`).

mod error;
pub use error::{GpisError, Result};
