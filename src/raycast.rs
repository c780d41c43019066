//! Bindings for `raycast`: borrow the arrays, release the GIL, call the core, convert back.
//!
//! Input normalisation (dtype, contiguity, shapes with argument names) is done by
//! `python/recon/raycast.py`; what reaches here is re-checked only as far as memory safety needs.

use std::sync::Arc;

use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray2, PyReadonlyArray3,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use raycast::{
    Affine, Camera, FaceCandidates, KdTree, Occluder, Target, TriMesh, VisibilityOptions,
};

// `slice` and `check_cols` are re-exported for the other bindings that import them from here.
use crate::arrays::mat;
pub(crate) use crate::arrays::{check_cols, slice};
use crate::errors::raycast_err;

pub(crate) fn poses(a: &PyReadonlyArray3<'_, f64>, name: &'static str) -> PyResult<Vec<Affine>> {
    let shape = a.shape();
    if shape[1] != 4 || shape[2] != 4 {
        return Err(PyValueError::new_err(format!(
            "invalid argument `{name}`: expected shape (n, 4, 4), got {shape:?}"
        )));
    }
    slice(a, name)?
        .chunks_exact(16)
        .map(|c| {
            Affine::from_matrix4(c.try_into().expect("chunk of 16"), name).map_err(raycast_err)
        })
        .collect()
}

/// A triangle mesh with its BVH (core: `raycast::TriMesh`).
#[pyclass(name = "RayMesh", module = "recon._core", frozen)]
pub struct PyRayMesh {
    pub(crate) inner: Arc<TriMesh>,
}

#[pymethods]
impl PyRayMesh {
    #[new]
    fn new(
        py: Python<'_>,
        vertices: PyReadonlyArray2<'_, f64>,
        faces: PyReadonlyArray2<'_, i64>,
    ) -> PyResult<Self> {
        check_cols(vertices.shape(), 3, "vertices")?;
        check_cols(faces.shape(), 3, "faces")?;
        let (v, f) = (slice(&vertices, "vertices")?, slice(&faces, "faces")?);
        let mesh = py.detach(|| TriMesh::new(v, f)).map_err(raycast_err)?;
        Ok(PyRayMesh {
            inner: Arc::new(mesh),
        })
    }

    /// First hits: (distance (r,), face (r,), point (r,3), normal (r,3), barycentric (r,2)).
    #[allow(clippy::type_complexity)]
    fn cast<'py>(
        &self,
        py: Python<'py>,
        origins: PyReadonlyArray2<'py, f64>,
        directions: PyReadonlyArray2<'py, f64>,
        min_distance: f64,
        max_distance: f64,
    ) -> PyResult<(
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<i64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray2<f64>>,
    )> {
        check_cols(origins.shape(), 3, "origins")?;
        check_cols(directions.shape(), 3, "directions")?;
        let (o, d) = (
            slice(&origins, "origins")?,
            slice(&directions, "directions")?,
        );
        let mesh = &*self.inner;
        let h = py
            .detach(|| mesh.cast_batch(o, d, min_distance, max_distance))
            .map_err(raycast_err)?;

        Ok((
            h.distance.into_pyarray(py),
            h.face.into_pyarray(py),
            mat(py, h.point.into_flattened(), 3)?,
            mat(py, h.normal.into_flattened(), 3)?,
            mat(py, h.barycentric.into_flattened(), 2)?,
        ))
    }

    /// Distance of each point (n, 3) to the nearest point of the surface: (n,).
    fn distance<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        check_cols(points.shape(), 3, "points")?;
        let p = slice(&points, "points")?;
        let mesh = &*self.inner;
        let d = py.detach(|| mesh.distance_batch(p)).map_err(raycast_err)?;
        Ok(d.into_pyarray(py))
    }

    /// Any-hit within [min_distance, max_distance]: (r,) bool.
    fn occluded<'py>(
        &self,
        py: Python<'py>,
        origins: PyReadonlyArray2<'py, f64>,
        directions: PyReadonlyArray2<'py, f64>,
        min_distance: f64,
        max_distance: f64,
    ) -> PyResult<Bound<'py, PyArray1<bool>>> {
        check_cols(origins.shape(), 3, "origins")?;
        check_cols(directions.shape(), 3, "directions")?;
        let (o, d) = (
            slice(&origins, "origins")?,
            slice(&directions, "directions")?,
        );
        let mesh = &*self.inner;
        let h = py
            .detach(|| mesh.occluded_batch(o, d, min_distance, max_distance))
            .map_err(raycast_err)?;
        Ok(h.into_pyarray(py))
    }

    /// Number of degenerate (never hit) faces.
    #[getter]
    fn n_degenerate(&self) -> usize {
        self.inner.n_degenerate()
    }

    /// Bounds of the non-degenerate triangles: (min (3,), max (3,)).
    #[getter]
    fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        let b = self.inner.bounds();
        (b.min, b.max)
    }
}

/// Nearest points of a set to hits on one mesh, by face (core: `raycast::FaceCandidates`).
#[pyclass(name = "RayTargets", module = "recon._core", frozen)]
pub struct PyRayTargets {
    mesh: Arc<TriMesh>,
    inner: Arc<FaceCandidates>,
}

#[pymethods]
impl PyRayTargets {
    #[new]
    fn new(
        py: Python<'_>,
        mesh: PyRef<'_, PyRayMesh>,
        points: PyReadonlyArray2<'_, f64>,
    ) -> PyResult<Self> {
        check_cols(points.shape(), 3, "points")?;
        let p = slice(&points, "points")?;
        let m = mesh.inner.clone();
        let fc = py
            .detach(|| FaceCandidates::new(&m, p))
            .map_err(raycast_err)?;
        Ok(PyRayTargets {
            mesh: m,
            inner: Arc::new(fc),
        })
    }

    /// Mean number of candidate points per face.
    #[getter]
    fn mean_shortlist(&self) -> f64 {
        self.inner.mean_shortlist()
    }
}

/// A camera beam (core: `raycast::Camera`).
#[pyclass(name = "RayCamera", module = "recon._core", frozen)]
pub struct PyRayCamera {
    pub(crate) inner: Arc<Camera>,
}

#[pymethods]
impl PyRayCamera {
    #[staticmethod]
    #[allow(clippy::too_many_arguments)]
    fn pinhole(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: usize,
        height: usize,
        stride: usize,
        near: f64,
        far: f64,
    ) -> PyResult<Self> {
        let c = Camera::pinhole(fx, fy, cx, cy, width, height, stride, near, far)
            .map_err(raycast_err)?;
        Ok(PyRayCamera { inner: Arc::new(c) })
    }

    #[staticmethod]
    fn angular(
        horizontal_angles: Vec<f64>,
        vertical_angles: Vec<f64>,
        near: f64,
        far: f64,
    ) -> PyResult<Self> {
        let c =
            Camera::angular(horizontal_angles, vertical_angles, near, far).map_err(raycast_err)?;
        Ok(PyRayCamera { inner: Arc::new(c) })
    }

    #[getter]
    fn rows(&self) -> usize {
        self.inner.rows()
    }

    #[getter]
    fn cols(&self) -> usize {
        self.inner.cols()
    }

    /// Unit ray directions in the camera frame, (rows, cols, 3).
    fn directions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let c = &self.inner;
        PyArray1::from_slice(py, c.directions().as_flattened()).reshape([c.rows(), c.cols(), 3])
    }
}

pub(crate) fn image<'py, T: numpy::Element>(
    py: Python<'py>,
    v: Vec<T>,
    rows: usize,
    cols: usize,
) -> PyResult<Bound<'py, PyArray2<T>>> {
    PyArray1::from_vec(py, v).reshape([rows, cols])
}

/// Render meshes with poses (k, 4, 4) camera_from_mesh: (depth, range, face, mesh) images.
#[pyfunction]
#[allow(clippy::type_complexity)]
fn ray_render<'py>(
    py: Python<'py>,
    camera: PyRef<'py, PyRayCamera>,
    meshes: Vec<PyRef<'py, PyRayMesh>>,
    camera_from_mesh: PyReadonlyArray3<'py, f64>,
    footprint: bool,
) -> PyResult<(
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<i64>>,
    Bound<'py, PyArray2<i64>>,
)> {
    let ps = poses(&camera_from_mesh, "camera_from_mesh")?;
    if ps.len() != meshes.len() {
        return Err(PyValueError::new_err(format!(
            "invalid argument `camera_from_mesh`: {} poses for {} meshes",
            ps.len(),
            meshes.len()
        )));
    }
    let ms: Vec<Arc<TriMesh>> = meshes.iter().map(|m| m.inner.clone()).collect();
    let cam = camera.inner.clone();
    let img = py.detach(|| {
        let scene: Vec<(&TriMesh, Affine)> =
            ms.iter().map(|m| &**m).zip(ps.iter().copied()).collect();
        raycast::render(&cam, &scene, footprint)
    });
    let (r, c) = (img.rows, img.cols);
    Ok((
        image(py, img.depth, r, c)?,
        image(py, img.range, r, c)?,
        image(py, img.face, r, c)?,
        image(py, img.mesh, r, c)?,
    ))
}

/// Occluder meshes with their pose arrays (one `(n, 4, 4)` array per mesh).
type Occluders = (Vec<Arc<TriMesh>>, Vec<Vec<Affine>>);

fn occluders(
    meshes: &[PyRef<'_, PyRayMesh>],
    poses_: &[PyReadonlyArray3<'_, f64>],
) -> PyResult<Occluders> {
    if meshes.len() != poses_.len() {
        return Err(PyValueError::new_err(
            "invalid argument `occluders`: one pose array per mesh",
        ));
    }
    let ps = poses_
        .iter()
        .map(|p| poses(p, "occluders"))
        .collect::<PyResult<_>>()?;
    Ok((meshes.iter().map(|m| m.inner.clone()).collect(), ps))
}

/// The visibility's CSR arrays as a dict (keys as in `python/recon/raycast.py`).
fn csr_dict<'py>(
    py: Python<'py>,
    c: raycast::VisibilityCsr,
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let d = pyo3::types::PyDict::new(py);
    d.set_item("face_offsets", c.face_offsets.into_pyarray(py))?;
    d.set_item("faces", c.faces.into_pyarray(py))?;
    d.set_item("index_offsets", c.index_offsets.into_pyarray(py))?;
    d.set_item("indices", c.indices.into_pyarray(py))?;
    d.set_item("point_offsets", c.point_offsets.into_pyarray(py))?;
    d.set_item("points", mat(py, c.points, 3)?)?;
    d.set_item("union_offsets", c.union_offsets.into_pyarray(py))?;
    d.set_item("unions", c.unions.into_pyarray(py))?;
    d.set_item("vertex_offsets", c.vertex_offsets.into_pyarray(py))?;
    d.set_item("vertices", c.vertices.into_pyarray(py))?;
    d.set_item(
        "vertex_union_offsets",
        c.vertex_union_offsets.into_pyarray(py),
    )?;
    d.set_item("vertex_unions", c.vertex_unions.into_pyarray(py))?;
    d.set_item("rays", c.rays.into_pyarray(py))?;
    d.set_item("hits", c.hits.into_pyarray(py))?;
    d.set_item("occluded", c.occluded.into_pyarray(py))?;
    Ok(d)
}

/// Trajectory visibility; results flattened CSR-style, see `python/recon/raycast.py`.
/// `points` (nearest point by k-d tree) and `targets` (per-face candidate lists) are two ways
/// to name the same kind of target: at most one may be given.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn ray_visible<'py>(
    py: Python<'py>,
    mesh: PyRef<'py, PyRayMesh>,
    camera: PyRef<'py, PyRayCamera>,
    camera_from_object: PyReadonlyArray3<'py, f64>,
    n_trajectories: usize,
    occluder_meshes: Vec<PyRef<'py, PyRayMesh>>,
    occluder_poses: Vec<PyReadonlyArray3<'py, f64>>,
    points: Option<PyReadonlyArray2<'py, f64>>,
    targets: Option<PyRef<'py, PyRayTargets>>,
    footprint: bool,
    keep_points: bool,
    face_vertices: bool,
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let obj_poses = poses(&camera_from_object, "camera_from_object")?;
    let (occ_meshes, occ_poses) = occluders(&occluder_meshes, &occluder_poses)?;
    if points.is_some() && targets.is_some() {
        return Err(PyValueError::new_err(
            "invalid arguments `points` and `targets`: give at most one of them",
        ));
    }
    let pts = match &points {
        Some(p) => {
            check_cols(p.shape(), 3, "points")?;
            Some(slice(p, "points")?)
        }
        None => None,
    };
    if let Some(t) = &targets {
        if !Arc::ptr_eq(&t.mesh, &mesh.inner) {
            return Err(PyValueError::new_err(
                "invalid argument `targets`: built for another mesh",
            ));
        }
    }
    let fc = targets.as_ref().map(|t| t.inner.clone());
    let (m, cam) = (mesh.inner.clone(), camera.inner.clone());
    let opts = VisibilityOptions {
        footprint,
        keep_points,
        face_vertices,
    };
    let c = py
        .detach(|| {
            let kd = pts.map(KdTree::new).transpose()?;
            let target = match (&fc, &kd) {
                (Some(f), _) => Target::FaceCandidates(f),
                (None, Some(k)) => Target::NearestPoint(k),
                (None, None) => Target::FaceVertex,
            };
            let occ: Vec<Occluder> = occ_meshes
                .iter()
                .zip(&occ_poses)
                .map(|(m, p)| Occluder {
                    mesh: m,
                    camera_from_occluder: p,
                })
                .collect();
            raycast::visible(&m, &cam, &obj_poses, n_trajectories, &occ, target, opts)
                .map(|v| v.to_csr())
        })
        .map_err(raycast_err)?;
    csr_dict(py, c)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyRayMesh>()?;
    m.add_class::<PyRayCamera>()?;
    m.add_class::<PyRayTargets>()?;
    m.add_function(wrap_pyfunction!(ray_render, m)?)?;
    m.add_function(wrap_pyfunction!(ray_visible, m)?)?;
    Ok(())
}
