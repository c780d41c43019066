//! `recon._core`: thin pyo3 bindings over the pure-Rust cores.
//!
//! Each binding borrows numpy arrays, releases the GIL (`py.detach`), calls the core crate and
//! converts back. Error mapping lives in one place: [`errors`].

use pyo3::prelude::*;

mod arrays;
mod errors;
mod fusion;
mod gpis;
mod planning;
mod raycast;
mod sensor;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    fusion::register(m)?;
    gpis::register(m)?;
    planning::register(m)?;
    raycast::register(m)?;
    sensor::register(m)?;
    Ok(())
}
