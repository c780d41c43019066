//! Depth rendering of one or more meshes by casting the camera's beam.

use rayon::prelude::*;

use crate::camera::{Camera, Footprint};
use crate::geom::{Affine, Vec3};
use crate::mesh::{inclusive, TriMesh};

/// A rendered beam, `rows x cols`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    /// Rows of the beam.
    pub rows: usize,
    /// Columns of the beam.
    pub cols: usize,
    /// z-depth (distance along the optical axis), metres; `inf` where nothing is hit.
    pub depth: Vec<f64>,
    /// Distance along the ray, metres; `inf` where nothing is hit.
    pub range: Vec<f64>,
    /// Face index of the nearest hit, `-1` where nothing is hit.
    pub face: Vec<i64>,
    /// Index into the scene of the mesh hit, `-1` where nothing is hit.
    pub mesh: Vec<i64>,
}

/// One mesh of a scene prepared for casting from the camera.
pub(crate) struct Placed<'a> {
    pub mesh: &'a TriMesh,
    /// `mesh_from_camera`.
    pub inv: Affine,
    /// Camera centre in the mesh frame.
    pub origin: Vec3,
    /// Rays that can hit the mesh (None: none can).
    pub footprint: Option<Footprint>,
}

impl<'a> Placed<'a> {
    pub fn new(
        camera: &Camera,
        mesh: &'a TriMesh,
        camera_from_mesh: &Affine,
        z_near: f64,
        use_footprint: bool,
    ) -> Self {
        let inv = camera_from_mesh.inverse();
        let full = Footprint {
            r0: 0,
            r1: camera.rows(),
            c0: 0,
            c1: camera.cols(),
        };
        let footprint = if use_footprint {
            let c = mesh.bounds().corners().map(|p| camera_from_mesh.point(p));
            camera.footprint_between(&c, z_near, camera.far())
        } else {
            Some(full)
        };
        Placed {
            mesh,
            origin: inv.translation(),
            inv,
            footprint,
        }
    }
}

/// Render `scene` (meshes with their `camera_from_mesh` poses) with `camera`: for every ray the
/// nearest hit over all meshes with z-depth in `[near, far]`. With `use_footprint`, each mesh is
/// only cast for the rays inside its projected bounding box (same result, fewer casts).
pub fn render(camera: &Camera, scene: &[(&TriMesh, Affine)], use_footprint: bool) -> DepthImage {
    let placed: Vec<Placed> = scene
        .iter()
        .map(|(m, p)| Placed::new(camera, m, p, camera.near(), use_footprint))
        .collect();
    let (rows, cols) = (camera.rows(), camera.cols());
    let dirs = camera.directions();
    let px: Vec<(f64, f64, i64, i64)> = (0..rows)
        .into_par_iter()
        .flat_map_iter(|i| {
            let placed = &placed;
            (0..cols).map(move |j| {
                let k = i * cols + j;
                let d = dirs[k];
                let (tmin, tmax) = camera.t_range(k);
                let mut best = inclusive(tmax);
                let mut out = (f64::INFINITY, f64::INFINITY, -1i64, -1i64);
                for (mi, p) in placed.iter().enumerate() {
                    if !p.footprint.is_some_and(|f| f.contains(i, j)) {
                        continue;
                    }
                    if let Some(h) = p.mesh.cast_excl(p.origin, p.inv.vector(d), tmin, best) {
                        best = h.t;
                        out = (h.t * d[2], h.t, h.face as i64, mi as i64);
                    }
                }
                out
            })
        })
        .collect();
    let mut img = DepthImage {
        rows,
        cols,
        depth: Vec::with_capacity(px.len()),
        range: Vec::with_capacity(px.len()),
        face: Vec::with_capacity(px.len()),
        mesh: Vec::with_capacity(px.len()),
    };
    for (z, t, f, m) in px {
        img.depth.push(z);
        img.range.push(t);
        img.face.push(f);
        img.mesh.push(m);
    }
    img
}
