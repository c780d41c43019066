//! Bindings for `gpis_core`: borrow arrays, release the GIL, call the core, convert back.
//!
//! Shape checks name the argument; dtype/contiguity conversion happens in `recon.gpis`
//! (`np.ascontiguousarray(..., dtype=np.float64)`), so these functions take `float64` only.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use gpis_core::faer;
use gpis_core::faer::prelude::ReborrowMut;
use gpis_core::{EntropyContext, Gp, Kernel, KernelKind, PriorMean};

use crate::errors::gpis_err;

/// Copy an `(m, 3)` array into points; `name` appears in the error.
fn points_of(name: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<[f64; 3]>> {
    let v = a.as_array();
    if v.ncols() != 3 {
        return Err(PyValueError::new_err(format!(
            "invalid argument `{name}`: expected shape (m, 3), got {:?}",
            v.shape()
        )));
    }
    Ok(v.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

/// `(mean, variance)` arrays returned by `predict`.
type MeanVar<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>);

fn kind_of(kernel: &str) -> PyResult<KernelKind> {
    match kernel {
        "se" => Ok(KernelKind::SquaredExponential),
        "matern52" => Ok(KernelKind::Matern52),
        "thin_plate" => Ok(KernelKind::ThinPlate),
        other => Err(PyValueError::new_err(format!(
            "invalid argument `kernel`: unknown kernel {other:?} (expected 'se', 'matern52' or \
             'thin_plate')"
        ))),
    }
}

fn mat_to_py<'py>(py: Python<'py>, m: &faer::Mat<f64>) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((m.nrows(), m.ncols()), |(i, j)| m[(i, j)]).into_pyarray(py)
}

/// A fitted exact GP (thin wrapper of `gpis_core::Gp`).
#[pyclass(module = "recon._core", name = "GpModel", frozen)]
pub struct PyGp {
    inner: Gp,
}

#[pymethods]
impl PyGp {
    /// Fit on `points` (n, 3) and `values` (n,).
    #[staticmethod]
    #[pyo3(signature = (points, values, kernel, length_scale, variance, noise,
                        prior_centre=None, prior_rotation=None, prior_semi_axes=None))]
    #[allow(clippy::too_many_arguments)]
    fn fit(
        py: Python<'_>,
        points: PyReadonlyArray2<'_, f64>,
        values: PyReadonlyArray1<'_, f64>,
        kernel: &str,
        length_scale: f64,
        variance: f64,
        noise: f64,
        prior_centre: Option<[f64; 3]>,
        prior_rotation: Option<[[f64; 3]; 3]>,
        prior_semi_axes: Option<[f64; 3]>,
    ) -> PyResult<Self> {
        let kind = kind_of(kernel)?;
        let x = points_of("points", &points)?;
        let y: Vec<f64> = values.as_array().iter().copied().collect();
        let prior = match (prior_centre, prior_rotation, prior_semi_axes) {
            (None, None, None) => PriorMean::Zero,
            (Some(c), Some(r), Some(a)) => PriorMean::ellipsoid(c, r, a).map_err(gpis_err)?,
            _ => {
                return Err(PyValueError::new_err(
                    "invalid argument `prior`: give prior_centre, prior_rotation and \
                     prior_semi_axes together",
                ))
            }
        };
        let inner = py
            .detach(|| {
                let k = Kernel::new(kind, length_scale, variance)?;
                Gp::fit(k, noise, prior, x, y)
            })
            .map_err(gpis_err)?;
        Ok(Self { inner })
    }

    /// `(mean (m,), variance (m,))`; the variance is empty unless `with_variance`.
    #[pyo3(signature = (query, with_variance=true))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        query: PyReadonlyArray2<'py, f64>,
        with_variance: bool,
    ) -> PyResult<MeanVar<'py>> {
        let q = points_of("query", &query)?;
        let (m, v) = py
            .detach(|| self.inner.predict(&q, with_variance))
            .map_err(gpis_err)?;
        Ok((PyArray1::from_vec(py, m), PyArray1::from_vec(py, v)))
    }

    /// Gradient of the mean, (m, 3).
    fn mean_gradient<'py>(
        &self,
        py: Python<'py>,
        query: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = points_of("query", &query)?;
        let g = py
            .detach(|| self.inner.mean_gradient(&q))
            .map_err(gpis_err)?;
        let m = g.len();
        Ok(Array2::from_shape_fn((m, 3), |(i, d)| g[i][d]).into_pyarray(py))
    }

    /// Mean on the tensor grid `x x y x z`, flat in C order.
    fn mean_on_grid<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
        y: PyReadonlyArray1<'py, f64>,
        z: PyReadonlyArray1<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let (ax, ay, az) = (x.as_slice()?, y.as_slice()?, z.as_slice()?);
        let out = py
            .detach(|| self.inner.mean_on_grid([ax, ay, az]))
            .map_err(gpis_err)?;
        Ok(PyArray1::from_vec(py, out))
    }

    /// Posterior covariance (m, m) at `points`, optionally with noise on the diagonal.
    #[pyo3(signature = (points, add_noise=true))]
    fn posterior_covariance<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<'py, f64>,
        add_noise: bool,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let q = points_of("points", &points)?;
        let c = py
            .detach(|| {
                self.inner
                    .posterior_covariance(&q, add_noise, gpis_core::linalg::par_big())
            })
            .map_err(gpis_err)?;
        Ok(mat_to_py(py, &c))
    }

    fn log_marginal_likelihood(&self) -> f64 {
        self.inner.log_marginal_likelihood()
    }

    /// Gradient in (log length_scale, log variance, log noise).
    fn log_marginal_likelihood_gradient(&self, py: Python<'_>) -> [f64; 3] {
        py.detach(|| self.inner.log_marginal_likelihood_gradient())
    }

    fn conditional_entropy(
        &self,
        py: Python<'_>,
        points_c: PyReadonlyArray2<'_, f64>,
    ) -> PyResult<f64> {
        let q = points_of("points_c", &points_c)?;
        py.detach(|| self.inner.conditional_entropy(&q))
            .map_err(gpis_err)
    }

    fn entropy_context(
        &self,
        py: Python<'_>,
        points_e: PyReadonlyArray2<'_, f64>,
    ) -> PyResult<PyEntropyContext> {
        let q = points_of("points_e", &points_e)?;
        let inner = py
            .detach(|| EntropyContext::new(&self.inner, &q))
            .map_err(gpis_err)?;
        Ok(PyEntropyContext { inner })
    }

    #[getter]
    fn alpha<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, self.inner.alpha())
    }

    #[getter]
    fn jitter(&self) -> f64 {
        self.inner.jitter()
    }

    #[getter]
    fn n(&self) -> usize {
        self.inner.n()
    }
}

/// Precomputed posterior covariance of a candidate set (thin wrapper of
/// `gpis_core::EntropyContext`).
#[pyclass(module = "recon._core", name = "EntropyContext", frozen)]
pub struct PyEntropyContext {
    inner: EntropyContext,
}

#[pymethods]
impl PyEntropyContext {
    fn entropy(&self, py: Python<'_>, indices: PyReadonlyArray1<'_, i64>) -> PyResult<f64> {
        let idx: Vec<i64> = indices.as_array().iter().copied().collect();
        py.detach(|| self.inner.entropy(&idx)).map_err(gpis_err)
    }

    fn entropy_many<'py>(
        &self,
        py: Python<'py>,
        subsets: Vec<PyReadonlyArray1<'py, i64>>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let sets: Vec<Vec<i64>> = subsets
            .iter()
            .map(|s| s.as_array().iter().copied().collect())
            .collect();
        let out = py
            .detach(|| self.inner.entropy_many(&sets))
            .map_err(gpis_err)?;
        Ok(PyArray1::from_vec(py, out))
    }

    fn covariance<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        mat_to_py(py, self.inner.covariance())
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }
}

/// Lower Cholesky factor of a symmetric positive definite matrix (n, n) with bounded jitter
/// escalation; returns `(L, jitter)`.
#[pyfunction]
fn cholesky<'py>(
    py: Python<'py>,
    a: PyReadonlyArray2<'py, f64>,
) -> PyResult<(Bound<'py, PyArray2<f64>>, f64)> {
    let v = a.as_array();
    if v.nrows() != v.ncols() {
        return Err(PyValueError::new_err(format!(
            "invalid argument `a`: expected a square matrix, got {:?}",
            v.shape()
        )));
    }
    let n = v.nrows();
    // Factorised in a C-order buffer that becomes the returned array: viewed column-major it is
    // A^T, so its transpose is A (row-major); faer factorises any strides at the same speed, and
    // the row-wise copies in and out avoid two strided n^2 copies (at n = 4000 they cost as much
    // as the factorisation itself).
    let mut buf = vec![0.0; n * n];
    let fill = |mut d: faer::MatMut<'_, f64>| {
        for (i, row) in v.rows().into_iter().enumerate() {
            let dst = d.rb_mut().row_mut(i).try_as_row_major_mut();
            let dst = dst.expect("row-major view").as_slice_mut();
            match row.as_slice() {
                Some(src) => dst.copy_from_slice(src),
                None => dst.iter_mut().zip(row.iter()).for_each(|(d, s)| *d = *s),
            }
        }
    };
    let jitter = py
        .detach(|| {
            let l = faer::MatMut::from_column_major_slice_mut(&mut buf, n, n).transpose_mut();
            gpis_core::linalg::cholesky_jitter_in_place(l, fill, gpis_core::linalg::par_cholesky(n))
        })
        .map_err(gpis_err)?;
    let l = Array2::from_shape_vec((n, n), buf).expect("n * n entries");
    Ok((l.into_pyarray(py), jitter))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyGp>()?;
    m.add_class::<PyEntropyContext>()?;
    m.add_function(wrap_pyfunction!(cholesky, m)?)?;
    Ok(())
}
