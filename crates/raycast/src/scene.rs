//! A scene of mesh instances (meshes built once, poses given per frame), rendered in one call
//! into z-depth, surface-normal, incidence and instance-id images.
//!
//! Built on [`crate::render()`] (per-mesh footprint culling, nearest hit over all meshes); the
//! scene adds world poses, near-to-far ordering of the instances (a near hit shortens every later
//! cast) and shading quantities for the sensor model ([`crate::kinect`]).

use std::sync::Arc;

use rayon::prelude::*;

use crate::camera::Camera;
use crate::error::{RaycastError, Result};
use crate::geom::{Aabb, Affine, Vec3};
use crate::mesh::TriMesh;
use crate::raster::{rasterize, Grid};
use crate::render::{render, DepthImage};

/// Instances of meshes. Several instances may share one mesh (`Arc`); the BVHs are built once,
/// when the meshes are, and poses are passed to every [`Scene::render`] call.
#[derive(Clone, Debug)]
pub struct Scene {
    meshes: Vec<Arc<TriMesh>>,
}

/// A rendered beam of a [`Scene`], `rows x cols`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneImage {
    /// Rows of the beam.
    pub rows: usize,
    /// Columns of the beam.
    pub cols: usize,
    /// z-depth of the nearest hit, metres; `inf` where nothing is hit within `[near, far]`.
    pub depth: Vec<f64>,
    /// Distance along the ray, metres; `inf` where nothing is hit.
    pub range: Vec<f64>,
    /// Unit geometric normal of the hit face in the camera frame, turned to face the camera;
    /// NaN where nothing is hit.
    pub normal: Vec<Vec3>,
    /// Cosine of the incidence angle (between the ray and the normal), in `[0, 1]`; NaN where
    /// nothing is hit.
    pub cos_incidence: Vec<f64>,
    /// Index of the instance hit, `-1` where nothing is hit.
    pub instance: Vec<i64>,
    /// Face index (in the hit instance's mesh), `-1` where nothing is hit.
    pub face: Vec<i64>,
}

/// The depth pass of a [`Scene`] alone ([`Scene::render_depth`]): what a depth frame and a
/// robot self-filter need, without the shading quantities of [`SceneImage`].
#[derive(Clone, Debug, PartialEq)]
pub struct SceneDepth {
    /// Rows of the beam.
    pub rows: usize,
    /// Columns of the beam.
    pub cols: usize,
    /// z-depth of the nearest hit, metres; `inf` where nothing is hit within `[near, far]`.
    pub depth: Vec<f64>,
    /// Index of the instance hit, `-1` where nothing is hit.
    pub instance: Vec<i64>,
    /// Face index (in the hit instance's mesh), `-1` where nothing is hit.
    pub face: Vec<i64>,
}

/// `a_from_c = a_from_b * b_from_c`.
pub(crate) fn compose(a_from_b: &Affine, b_from_c: &Affine) -> Affine {
    let (a, b) = (&a_from_b.m, &b_from_c.m);
    let mut m = [[0.0; 4]; 3];
    for i in 0..3 {
        for j in 0..4 {
            m[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
        m[i][3] += a[i][3];
    }
    Affine { m }
}

/// Bounds of an affine image of a box.
pub(crate) fn transformed_bounds(b: &Aabb, a: &Affine) -> Aabb {
    let mut out = Aabb::empty();
    for c in b.corners() {
        out.grow(a.point(c));
    }
    out
}

impl Scene {
    /// Nearest hits (z-depth, face, instance as `mesh`): rasterised for pinhole beams, cast
    /// through [`render`] otherwise. `order` lists instances near to far.
    fn primary(
        &self,
        camera: &Camera,
        camera_from_instance: &[Affine],
        order: &[usize],
    ) -> DepthImage {
        if let Some(g) = Grid::of(camera) {
            // Instances whose bounding box no ray can reach (out of view or clip range) are
            // skipped before their vertices are transformed; the footprint is conservative.
            let seen: Vec<usize> = order
                .iter()
                .copied()
                .filter(|&k| {
                    let corners = self.meshes[k]
                        .bounds()
                        .corners()
                        .map(|c| camera_from_instance[k].point(c));
                    camera.footprint(&corners).is_some()
                })
                .collect();
            let meshes: Vec<&TriMesh> = seen.iter().map(|&k| &*self.meshes[k]).collect();
            let poses: Vec<Affine> = seen.iter().map(|&k| camera_from_instance[k]).collect();
            let ids: Vec<i64> = seen.iter().map(|&k| k as i64).collect();
            let r = rasterize(&g, &meshes, &poses, &ids);
            return DepthImage {
                rows: g.rows,
                cols: g.cols,
                range: Vec::new(),
                depth: r.depth,
                face: r.face,
                mesh: r.instance,
            };
        }
        let list: Vec<(&TriMesh, Affine)> = order
            .iter()
            .map(|&k| (&*self.meshes[k], camera_from_instance[k]))
            .collect();
        let mut img = render(camera, &list, true);
        for m in img.mesh.iter_mut().filter(|m| **m >= 0) {
            *m = order[*m as usize] as i64;
        }
        img
    }

    /// A scene of `meshes.len()` instances; instance `k` draws `meshes[k]`.
    ///
    /// Errors name `meshes` when the list is empty.
    pub fn new(meshes: Vec<Arc<TriMesh>>) -> Result<Self> {
        if meshes.is_empty() {
            return Err(RaycastError::invalid("meshes", "scene has no meshes"));
        }
        Ok(Scene { meshes })
    }

    /// Number of instances.
    pub fn len(&self) -> usize {
        self.meshes.len()
    }

    /// Always false (a scene has at least one instance).
    pub fn is_empty(&self) -> bool {
        self.meshes.is_empty()
    }

    /// The mesh of instance `k`.
    pub fn mesh(&self, k: usize) -> &TriMesh {
        &self.meshes[k]
    }

    /// `camera_from_instance` for every instance; checks the pose count.
    pub(crate) fn camera_poses(
        &self,
        world_from_camera: &Affine,
        world_from_instance: &[Affine],
    ) -> Result<Vec<Affine>> {
        if world_from_instance.len() != self.meshes.len() {
            return Err(RaycastError::LengthMismatch {
                name: "world_from_instance",
                other: "meshes",
                got: world_from_instance.len(),
                expected: self.meshes.len(),
            });
        }
        let camera_from_world = world_from_camera.inverse();
        Ok(world_from_instance
            .iter()
            .map(|p| compose(&camera_from_world, p))
            .collect())
    }

    /// Render every instance at its pose `world_from_instance[k]` from a camera at
    /// `world_from_camera` (OpenCV frame): the nearest hit over all instances for every ray.
    pub fn render(
        &self,
        camera: &Camera,
        world_from_camera: &Affine,
        world_from_instance: &[Affine],
    ) -> Result<SceneImage> {
        let camera_from_instance = self.camera_poses(world_from_camera, world_from_instance)?;
        Ok(self.render_in_camera(camera, &camera_from_instance))
    }

    /// [`Scene::render`] without the shading pass: z-depth, instance and face images, the same
    /// as [`Scene::render`]'s to the bit.
    pub fn render_depth(
        &self,
        camera: &Camera,
        world_from_camera: &Affine,
        world_from_instance: &[Affine],
    ) -> Result<SceneDepth> {
        let camera_from_instance = self.camera_poses(world_from_camera, world_from_instance)?;
        let img = self.nearest(camera, &camera_from_instance);
        Ok(SceneDepth {
            rows: img.rows,
            cols: img.cols,
            depth: img.depth,
            instance: img.mesh,
            face: img.face,
        })
    }

    /// Nearest hits of every instance, instance ids in `img.mesh` (poses in the camera frame).
    fn nearest(&self, camera: &Camera, camera_from_instance: &[Affine]) -> DepthImage {
        // Near to far: a near hit bounds every later cast of the same ray.
        let near_z: Vec<f64> = self
            .meshes
            .iter()
            .zip(camera_from_instance)
            .map(|(m, p)| transformed_bounds(&m.bounds(), p).min[2])
            .collect();
        let mut order: Vec<usize> = (0..self.meshes.len()).collect();
        order.sort_by(|&a, &b| near_z[a].total_cmp(&near_z[b]));
        self.primary(camera, camera_from_instance, &order)
    }

    /// [`Scene::render`] with poses already in the camera frame (validated length).
    pub(crate) fn render_in_camera(
        &self,
        camera: &Camera,
        camera_from_instance: &[Affine],
    ) -> SceneImage {
        let img = self.nearest(camera, camera_from_instance);
        let dirs = camera.directions();
        // Normals map with the inverse transpose of camera_from_instance's linear part.
        let inv: Vec<Affine> = camera_from_instance.iter().map(|p| p.inverse()).collect();
        // Every output is computed per pixel in parallel straight into its fresh buffer (a
        // sequential fill of ~15 MB per frame, page faults included, cost more than the cast).
        // The hit face's normal in the camera frame (unnormalised), its length and its dot with
        // the ray; None where nothing is hit.
        let hit = |k: usize| {
            let inst = usize::try_from(img.mesh[k]).ok()?;
            let nm = self.meshes[inst].normals()[img.face[k] as usize];
            let m = &inv[inst].m;
            let mut nc = [0.0; 3];
            for r in 0..3 {
                nc[r] = m[0][r] * nm[0] + m[1][r] * nm[1] + m[2][r] * nm[2];
            }
            let l = (nc[0] * nc[0] + nc[1] * nc[1] + nc[2] * nc[2]).sqrt();
            let d = dirs[k];
            Some((nc, l, (nc[0] * d[0] + nc[1] * d[1] + nc[2] * d[2]) / l))
        };
        let (mut normal, mut cos_incidence) = (Vec::new(), Vec::new());
        (0..img.depth.len())
            .into_par_iter()
            .map(|k| match hit(k) {
                Some((nc, l, c)) => {
                    let s = if c > 0.0 { -1.0 / l } else { 1.0 / l };
                    ([nc[0] * s, nc[1] * s, nc[2] * s], c.abs().min(1.0))
                }
                None => ([f64::NAN; 3], f64::NAN),
            })
            .unzip_into_vecs(&mut normal, &mut cos_incidence);
        let mut range = Vec::new();
        img.depth
            .par_iter()
            .zip(dirs.par_iter())
            .map(|(z, d)| z / d[2])
            .collect_into_vec(&mut range);
        // The raster's instance image is already -1 where nothing is hit.
        let instance = img.mesh;
        SceneImage {
            range,
            rows: img.rows,
            cols: img.cols,
            depth: img.depth,
            normal,
            cos_incidence,
            instance,
            face: img.face,
        }
    }
}
