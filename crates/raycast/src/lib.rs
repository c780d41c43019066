//! Batched ray casting against triangle meshes, pure Rust.
//!
//! No pyo3 here: the Python bindings live in the root crate (`src/`).

mod error;
pub use error::{RaycastError, Result};
