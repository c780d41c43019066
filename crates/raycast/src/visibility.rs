//! Trajectory visibility (Algorithm 4 of the paper, with gripper occlusion): which surface points
//! the camera sees at each waypoint of each candidate trajectory, and their union per trajectory.
//!
//! Fast paths: rays are cast in the object frame (the bundle is transformed, not the mesh); only
//! rays inside the projected footprint of the object's bounding box are cast; every ray first
//! meets the BVH root box, so rays that miss the object's bounds cost one slab test. Occluders are
//! tested (any-hit, up to the object hit) only for rays that hit the object and lie inside the
//! occluder's own footprint. Waypoints run in parallel (rayon).

use rayon::prelude::*;

use crate::camera::{Camera, Footprint};
use crate::error::{RaycastError, Result};
use crate::geom::{add, dot, scale, sub, Affine, Vec3};
use crate::kdtree::KdTree;
use crate::mesh::{inclusive, TriMesh};
use crate::render::Placed;
use crate::targets::FaceCandidates;

/// What a visible hit maps to.
#[derive(Clone, Copy, Debug)]
pub enum Target<'a> {
    /// The vertex of the hit face nearest to the hit point (index into the mesh's vertices).
    FaceVertex,
    /// The nearest point of a given set (index into that set).
    NearestPoint(&'a KdTree),
    /// The same nearest point, from the hit face's shortlist ([`FaceCandidates`], built for
    /// this mesh): identical indices, a few distances per hit instead of a tree search.
    FaceCandidates(&'a FaceCandidates),
}

/// An occluding mesh with one `camera_from_occluder` pose per waypoint (same layout as the
/// object's poses).
#[derive(Clone, Copy, Debug)]
pub struct Occluder<'a> {
    /// The occluder's mesh in its own frame.
    pub mesh: &'a TriMesh,
    /// Poses, trajectory-major, one per waypoint.
    pub camera_from_occluder: &'a [Affine],
}

/// Options of [`visible`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct VisibilityOptions {
    /// Cast only the rays inside the projected bounding box of the object (identical result).
    pub footprint: bool,
    /// Keep the observed hit points (object frame) of every waypoint.
    pub keep_points: bool,
    /// Also map every visible hit to the nearest vertex of its face
    /// ([`WaypointVisibility::vertices`], [`Visibility::vertex_unions`]) whatever the target:
    /// the candidate points and the seen vertices from one casting pass.
    pub face_vertices: bool,
}

impl Default for VisibilityOptions {
    fn default() -> Self {
        VisibilityOptions {
            footprint: true,
            keep_points: true,
            face_vertices: false,
        }
    }
}

/// What one waypoint sees.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WaypointVisibility {
    /// Sorted unique indices of the visible faces.
    pub faces: Vec<u32>,
    /// Sorted unique target indices (vertices or given points) seen.
    pub indices: Vec<u32>,
    /// With [`VisibilityOptions::face_vertices`]: sorted unique nearest face vertices of the
    /// visible hits (else empty).
    pub vertices: Vec<u32>,
    /// Observed surface points in the object frame, one per unoccluded hit ray (beam order).
    pub points: Vec<Vec3>,
    /// Rays cast against the object.
    pub rays: usize,
    /// Rays that hit the object (before occlusion).
    pub hits: usize,
    /// Of those, rays whose hit an occluder hides.
    pub occluded: usize,
}

/// Visibility of T trajectories x M waypoints.
#[derive(Clone, Debug, PartialEq)]
pub struct Visibility {
    /// T.
    pub n_trajectories: usize,
    /// M.
    pub n_waypoints: usize,
    /// T * M entries, trajectory-major.
    pub waypoints: Vec<WaypointVisibility>,
    /// Per trajectory, the sorted unique union of the waypoints' `indices` (S_c).
    pub unions: Vec<Vec<u32>>,
    /// Per trajectory, the union of the waypoints' `vertices` (empty without
    /// [`VisibilityOptions::face_vertices`]).
    pub vertex_unions: Vec<Vec<u32>>,
}

impl Visibility {
    /// Size of each trajectory's union, `(T,)`.
    pub fn counts(&self) -> Vec<usize> {
        self.unions.iter().map(|u| u.len()).collect()
    }

    /// Waypoint `m` of trajectory `t`.
    pub fn waypoint(&self, t: usize, m: usize) -> &WaypointVisibility {
        &self.waypoints[t * self.n_waypoints + m]
    }
}

/// [`Visibility`] packed as compressed sparse rows: each ragged list of the T * M waypoints (or
/// the T unions) is one flat array plus an offset array, so waypoint `w`'s faces are
/// `faces[face_offsets[w]..face_offsets[w + 1]]`. `i64` throughout, numpy's index type.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct VisibilityCsr {
    /// `T * M + 1` offsets into `faces`.
    pub face_offsets: Vec<i64>,
    /// [`WaypointVisibility::faces`] of every waypoint, concatenated.
    pub faces: Vec<i64>,
    /// `T * M + 1` offsets into `indices`.
    pub index_offsets: Vec<i64>,
    /// [`WaypointVisibility::indices`] of every waypoint, concatenated.
    pub indices: Vec<i64>,
    /// `T * M + 1` offsets into the rows of `points`.
    pub point_offsets: Vec<i64>,
    /// [`WaypointVisibility::points`] of every waypoint, concatenated, `(k, 3)` row-major.
    pub points: Vec<f64>,
    /// `T + 1` offsets into `unions`.
    pub union_offsets: Vec<i64>,
    /// [`Visibility::unions`] concatenated.
    pub unions: Vec<i64>,
    /// `T * M + 1` offsets into `vertices`.
    pub vertex_offsets: Vec<i64>,
    /// [`WaypointVisibility::vertices`] of every waypoint, concatenated.
    pub vertices: Vec<i64>,
    /// `T + 1` offsets into `vertex_unions`.
    pub vertex_union_offsets: Vec<i64>,
    /// [`Visibility::vertex_unions`] concatenated.
    pub vertex_unions: Vec<i64>,
    /// [`WaypointVisibility::rays`] per waypoint, `(T * M,)`.
    pub rays: Vec<i64>,
    /// [`WaypointVisibility::hits`] per waypoint, `(T * M,)`.
    pub hits: Vec<i64>,
    /// [`WaypointVisibility::occluded`] per waypoint, `(T * M,)`.
    pub occluded: Vec<i64>,
}

/// Append `items` to `flat` and its end to `offsets`.
fn push_row<T: Copy>(flat: &mut Vec<i64>, offsets: &mut Vec<i64>, items: &[T])
where
    i64: From<T>,
{
    flat.extend(items.iter().map(|&x| i64::from(x)));
    offsets.push(flat.len() as i64);
}

impl Visibility {
    /// Pack into [`VisibilityCsr`] (the layout the Python bindings hand to numpy).
    pub fn to_csr(&self) -> VisibilityCsr {
        let n = self.waypoints.len();
        let mut c = VisibilityCsr {
            face_offsets: Vec::with_capacity(n + 1),
            index_offsets: Vec::with_capacity(n + 1),
            point_offsets: Vec::with_capacity(n + 1),
            union_offsets: Vec::with_capacity(self.unions.len() + 1),
            ..Default::default()
        };
        c.face_offsets.push(0);
        c.index_offsets.push(0);
        c.point_offsets.push(0);
        c.union_offsets.push(0);
        c.vertex_offsets.push(0);
        c.vertex_union_offsets.push(0);
        for w in &self.waypoints {
            push_row(&mut c.faces, &mut c.face_offsets, &w.faces);
            push_row(&mut c.indices, &mut c.index_offsets, &w.indices);
            push_row(&mut c.vertices, &mut c.vertex_offsets, &w.vertices);
            c.points.extend(w.points.iter().flatten());
            c.point_offsets.push((c.points.len() / 3) as i64);
        }
        c.rays = self.waypoints.iter().map(|w| w.rays as i64).collect();
        c.hits = self.waypoints.iter().map(|w| w.hits as i64).collect();
        c.occluded = self.waypoints.iter().map(|w| w.occluded as i64).collect();
        for u in &self.unions {
            push_row(&mut c.unions, &mut c.union_offsets, u);
        }
        for u in &self.vertex_unions {
            push_row(&mut c.vertex_unions, &mut c.vertex_union_offsets, u);
        }
        c
    }
}

fn nearest_face_vertex(mesh: &TriMesh, face: u32, p: Vec3) -> u32 {
    let f = mesh.faces()[face as usize];
    let v = mesh.vertices();
    let mut best = (f64::INFINITY, u32::MAX);
    for &k in &f {
        let d = sub(v[k as usize], p);
        let d2 = dot(d, d);
        if d2 < best.0 || (d2 == best.0 && k < best.1) {
            best = (d2, k);
        }
    }
    best.1
}

/// Visibility of `mesh` (the surface, object frame) from `camera` for T = `n_trajectories`
/// trajectories of `camera_from_object.len() / T` waypoints each (poses trajectory-major).
///
/// A ray sees the surface at its first hit with z-depth in `[near, far]` unless an occluder is hit
/// strictly nearer along the ray (occluders block from the camera centre on, regardless of
/// `near`). Errors: `camera_from_object` empty or not divisible by T (named
/// `camera_from_object`), `n_trajectories` zero, an occluder with a different number of poses
/// (named `occluders`).
pub fn visible(
    mesh: &TriMesh,
    camera: &Camera,
    camera_from_object: &[Affine],
    n_trajectories: usize,
    occluders: &[Occluder],
    target: Target,
    opts: VisibilityOptions,
) -> Result<Visibility> {
    if n_trajectories == 0 {
        return Err(RaycastError::invalid("n_trajectories", "must be >= 1"));
    }
    let n = camera_from_object.len();
    if n == 0 || !n.is_multiple_of(n_trajectories) {
        return Err(RaycastError::invalid(
            "camera_from_object",
            format!("{n} poses cannot be split into {n_trajectories} trajectories of equal length"),
        ));
    }
    for o in occluders {
        if o.camera_from_occluder.len() != n {
            return Err(RaycastError::LengthMismatch {
                name: "occluders",
                other: "camera_from_object",
                got: o.camera_from_occluder.len(),
                expected: n,
            });
        }
    }
    if let Target::FaceCandidates(fc) = target {
        if fc.n_faces() != mesh.faces().len() {
            return Err(RaycastError::invalid(
                "points",
                format!(
                    "face candidates were built for {} faces, the mesh has {}",
                    fc.n_faces(),
                    mesh.faces().len()
                ),
            ));
        }
    }
    let n_waypoints = n / n_trajectories;
    let waypoints: Vec<WaypointVisibility> = (0..n)
        .into_par_iter()
        .map(|w| {
            waypoint(
                mesh,
                camera,
                &camera_from_object[w],
                occluders,
                w,
                target,
                opts,
            )
        })
        .collect();
    let unions = union_per_trajectory(&waypoints, n_waypoints, |w| &w.indices);
    let vertex_unions = if opts.face_vertices {
        union_per_trajectory(&waypoints, n_waypoints, |w| &w.vertices)
    } else {
        vec![Vec::new(); n_trajectories]
    };
    Ok(Visibility {
        n_trajectories,
        n_waypoints,
        waypoints,
        unions,
        vertex_unions,
    })
}

/// Per trajectory, the sorted unique union of `list(w)` over its waypoints.
fn union_per_trajectory(
    waypoints: &[WaypointVisibility],
    n_waypoints: usize,
    list: impl Fn(&WaypointVisibility) -> &Vec<u32> + Sync,
) -> Vec<Vec<u32>> {
    waypoints
        .par_chunks(n_waypoints)
        .map(|wps| {
            let mut u: Vec<u32> = Vec::with_capacity(wps.iter().map(|w| list(w).len()).sum());
            for w in wps {
                u.extend_from_slice(list(w));
            }
            u.sort_unstable();
            u.dedup();
            u
        })
        .collect()
}

fn waypoint(
    mesh: &TriMesh,
    camera: &Camera,
    camera_from_object: &Affine,
    occluders: &[Occluder],
    w: usize,
    target: Target,
    opts: VisibilityOptions,
) -> WaypointVisibility {
    let mut out = WaypointVisibility::default();
    let obj = Placed::new(
        camera,
        mesh,
        camera_from_object,
        camera.near(),
        opts.footprint,
    );
    let Some(fp) = obj.footprint else {
        return out;
    };
    // Occluders block from the camera centre on: footprint over z-depth [0, far].
    let occ: Vec<Placed> = occluders
        .iter()
        .map(|o| {
            Placed::new(
                camera,
                o.mesh,
                &o.camera_from_occluder[w],
                0.0,
                opts.footprint,
            )
        })
        .filter(|p| p.footprint.is_some())
        .collect();
    let cols = camera.cols();
    let dirs = camera.directions();
    let Footprint { r0, r1, c0, c1 } = fp;
    for i in r0..r1 {
        for j in c0..c1 {
            let k = i * cols + j;
            let d = dirs[k];
            let (tmin, tmax) = camera.t_range(k);
            out.rays += 1;
            let d_obj = obj.inv.vector(d);
            let Some(h) = mesh.cast_excl(obj.origin, d_obj, tmin, inclusive(tmax)) else {
                continue;
            };
            out.hits += 1;
            let hidden = occ.iter().any(|o| {
                o.footprint.is_some_and(|f| f.contains(i, j))
                    && o.mesh.occluded_excl(o.origin, o.inv.vector(d), 0.0, h.t)
            });
            if hidden {
                out.occluded += 1;
                continue;
            }
            let p = add(obj.origin, scale(d_obj, h.t));
            out.faces.push(h.face);
            if opts.keep_points {
                out.points.push(p);
            }
            out.indices.push(match target {
                Target::FaceVertex => nearest_face_vertex(mesh, h.face, p),
                Target::NearestPoint(kd) => kd.nearest(p),
                Target::FaceCandidates(fc) => fc.nearest(h.face, p),
            });
            if opts.face_vertices {
                out.vertices.push(nearest_face_vertex(mesh, h.face, p));
            }
        }
    }
    out.faces.sort_unstable();
    out.faces.dedup();
    out.indices.sort_unstable();
    out.indices.dedup();
    out.vertices.sort_unstable();
    out.vertices.dedup();
    out
}
