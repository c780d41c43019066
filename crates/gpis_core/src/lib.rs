//! Exact Gaussian process implicit surfaces (GPIS), pure Rust.
//!
//! - [`kernel`]: squared exponential (the paper's), Matern 5/2 and thin-plate kernels with
//!   gradients in the query point and in the log-hyperparameters;
//! - [`gp`]: exact GP fit (`K + noise I`, faer Cholesky with bounded jitter escalation), batched
//!   predictive mean / variance / mean gradient, posterior covariance, log marginal likelihood
//!   and its gradient, the mean on a tensor grid (separable for the SE kernel);
//! - [`entropy`]: the conditional entropy `H(S_c | S_t)` of Eq. 17-18 and its fast path for many
//!   subsets of one candidate set;
//! - [`prior`]: zero and ellipsoid/sphere prior means.
//!
//! No pyo3 here: the Python bindings live in the root crate (`src/`).

pub mod entropy;
mod error;
pub mod gp;
pub mod kernel;
pub mod linalg;
pub mod prior;

/// Re-exported so the binding crate uses the same faer types without its own dependency.
pub use faer;

pub use entropy::EntropyContext;
pub use error::{GpisError, Result};
pub use gp::Gp;
pub use kernel::{Kernel, KernelKind};
pub use prior::PriorMean;
