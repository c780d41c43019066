//! Triangle meshes with their BVH, and batched first-hit / any-hit casting.

use rayon::prelude::*;

use crate::bvh::{Bvh, RawHit, RayInv, Tri};
use crate::error::{RaycastError, Result};
use crate::geom::{add, cross, is_finite3, norm, scale, sub, Aabb, Vec3};

/// Rays per rayon task in batched casts.
const CHUNK: usize = 256;

/// A first hit: ray parameter, face, barycentric coordinates.
///
/// The hit point is `origin + t * direction` = `(1 - u - v) * v0 + u * v1 + v * v2` for the
/// face's vertices `(v0, v1, v2)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter; the distance in metres when the direction has unit length.
    pub t: f64,
    /// Index of the hit face in the mesh's face list.
    pub face: u32,
    /// Barycentric weight of the face's second vertex.
    pub u: f64,
    /// Barycentric weight of the face's third vertex.
    pub v: f64,
}

impl From<RawHit> for Hit {
    fn from(h: RawHit) -> Self {
        Hit {
            t: h.t,
            face: h.face,
            u: h.u,
            v: h.v,
        }
    }
}

/// Results of a batched cast, one entry per ray (struct of arrays).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RayHits {
    /// Distance along the unit direction, metres; `inf` for a miss.
    pub distance: Vec<f64>,
    /// Hit face index, `-1` for a miss.
    pub face: Vec<i64>,
    /// Hit point in the mesh frame; NaN for a miss.
    pub point: Vec<Vec3>,
    /// Unit geometric normal of the hit face (right-handed winding), NaN for a miss.
    pub normal: Vec<Vec3>,
    /// Barycentric `(u, v)` of the hit (weights of the face's 2nd and 3rd vertex), NaN for a miss.
    pub barycentric: Vec<[f64; 2]>,
}

/// A triangle mesh with its BVH built once. Immutable and `Sync`: share it across threads.
#[derive(Clone, Debug)]
pub struct TriMesh {
    vertices: Vec<Vec3>,
    faces: Vec<[u32; 3]>,
    normals: Vec<Vec3>,
    n_degenerate: usize,
    bounds: Aabb,
    bvh: Bvh,
}

/// Smallest t strictly above `tmax` for an inclusive upper limit (inf stays inf).
#[inline]
pub(crate) fn inclusive(tmax: f64) -> f64 {
    if tmax.is_finite() && tmax >= 0.0 {
        f64::from_bits(tmax.to_bits() + 1)
    } else {
        tmax
    }
}

impl TriMesh {
    /// Build a mesh from vertices `(n, 3)` and faces `(f, 3)` given as flat row-major slices.
    ///
    /// Errors name `vertices` or `faces`: empty arrays, lengths not a multiple of 3, non-finite
    /// vertices, face indices out of range, or no non-degenerate triangle at all. Degenerate
    /// triangles (zero area relative to their edge lengths) are kept in the face list but never
    /// hit; see [`TriMesh::n_degenerate`].
    pub fn new(vertices: &[f64], faces: &[i64]) -> Result<Self> {
        if vertices.is_empty() {
            return Err(RaycastError::invalid("vertices", "mesh has no vertices"));
        }
        if !vertices.len().is_multiple_of(3) {
            return Err(RaycastError::invalid(
                "vertices",
                "length is not a multiple of 3",
            ));
        }
        if faces.is_empty() {
            return Err(RaycastError::invalid("faces", "mesh has no faces"));
        }
        if !faces.len().is_multiple_of(3) {
            return Err(RaycastError::invalid(
                "faces",
                "length is not a multiple of 3",
            ));
        }
        if vertices.iter().any(|x| !x.is_finite()) {
            return Err(RaycastError::invalid("vertices", "contains NaN or inf"));
        }
        let nv = vertices.len() / 3;
        if nv > u32::MAX as usize || faces.len() / 3 > u32::MAX as usize {
            return Err(RaycastError::invalid("faces", "more than 2^32 elements"));
        }
        let verts: Vec<Vec3> = vertices
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let mut fs = Vec::with_capacity(faces.len() / 3);
        for (fi, c) in faces.chunks_exact(3).enumerate() {
            let mut f = [0u32; 3];
            for k in 0..3 {
                if c[k] < 0 || c[k] as usize >= nv {
                    return Err(RaycastError::invalid(
                        "faces",
                        format!("face {fi} has vertex index {} outside [0, {nv})", c[k]),
                    ));
                }
                f[k] = c[k] as u32;
            }
            fs.push(f);
        }
        let mut tris = Vec::with_capacity(fs.len());
        let mut ids = Vec::with_capacity(fs.len());
        let mut normals = Vec::with_capacity(fs.len());
        let mut bounds = Aabb::empty();
        let mut n_degenerate = 0;
        for (fi, f) in fs.iter().enumerate() {
            let (a, b, c) = (
                verts[f[0] as usize],
                verts[f[1] as usize],
                verts[f[2] as usize],
            );
            let e1 = sub(b, a);
            let e2 = sub(c, a);
            let n = cross(e1, e2);
            let nl = norm(n);
            let longest = norm(e1).max(norm(e2)).max(norm(sub(c, b)));
            if !(nl > 1e-12 * longest * longest) || !nl.is_finite() {
                n_degenerate += 1;
                normals.push([f64::NAN; 3]);
                continue;
            }
            normals.push(scale(n, 1.0 / nl));
            bounds.grow(a);
            bounds.grow(b);
            bounds.grow(c);
            tris.push(Tri::new(a, b, c));
            ids.push(fi as u32);
        }
        if tris.is_empty() {
            return Err(RaycastError::invalid(
                "faces",
                "every triangle is degenerate (zero area)",
            ));
        }
        let bvh = Bvh::build(tris, ids);
        Ok(TriMesh {
            vertices: verts,
            faces: fs,
            normals,
            n_degenerate,
            bounds,
            bvh,
        })
    }

    /// Vertices, mesh frame.
    pub fn vertices(&self) -> &[Vec3] {
        &self.vertices
    }

    /// Faces as vertex-index triples.
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    /// Unit face normals by winding (NaN for degenerate faces).
    pub fn normals(&self) -> &[Vec3] {
        &self.normals
    }

    /// Number of degenerate faces that are never hit.
    pub fn n_degenerate(&self) -> usize {
        self.n_degenerate
    }

    /// Bounds of the non-degenerate triangles.
    pub fn bounds(&self) -> Aabb {
        self.bounds
    }

    /// Closest hit along `origin + t * direction` with `tmin <= t <= tmax`. `direction` need not
    /// be unit length (then `t` is not a distance); it must be finite and non-zero.
    #[inline]
    pub fn cast(&self, origin: Vec3, direction: Vec3, tmin: f64, tmax: f64) -> Option<Hit> {
        let r = RayInv::new(origin, direction);
        self.bvh.closest(&r, tmin, inclusive(tmax)).map(Hit::from)
    }

    /// Closest hit with `tmin <= t < tlim` (exclusive limit; internal fast path).
    #[inline]
    pub(crate) fn cast_excl(
        &self,
        origin: Vec3,
        direction: Vec3,
        tmin: f64,
        tlim: f64,
    ) -> Option<Hit> {
        let r = RayInv::new(origin, direction);
        self.bvh.closest(&r, tmin, tlim).map(Hit::from)
    }

    /// Whether anything is hit with `tmin <= t <= tmax` (any-hit; stops at the first one).
    #[inline]
    pub fn occluded(&self, origin: Vec3, direction: Vec3, tmin: f64, tmax: f64) -> bool {
        let r = RayInv::new(origin, direction);
        self.bvh.any(&r, tmin, inclusive(tmax))
    }

    /// Any hit with `tmin <= t < tlim` (exclusive limit).
    #[inline]
    pub(crate) fn occluded_excl(
        &self,
        origin: Vec3,
        direction: Vec3,
        tmin: f64,
        tlim: f64,
    ) -> bool {
        let r = RayInv::new(origin, direction);
        self.bvh.any(&r, tmin, tlim)
    }

    /// Cast many rays in parallel. `origins` and `directions` are `(r, 3)` row-major; directions
    /// are normalised, so distances are in the units of the mesh (metres).
    pub fn cast_batch(
        &self,
        origins: &[f64],
        directions: &[f64],
        min_distance: f64,
        max_distance: f64,
    ) -> Result<RayHits> {
        validate_rays(origins, directions, min_distance, max_distance)?;
        let n = origins.len() / 3;
        let mut out = RayHits {
            distance: vec![0.0; n],
            face: vec![0; n],
            point: vec![[0.0; 3]; n],
            normal: vec![[0.0; 3]; n],
            barycentric: vec![[0.0; 2]; n],
        };
        out.distance
            .par_chunks_mut(CHUNK)
            .zip(out.face.par_chunks_mut(CHUNK))
            .zip(out.point.par_chunks_mut(CHUNK))
            .zip(out.normal.par_chunks_mut(CHUNK))
            .zip(out.barycentric.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each(|(c, ((((dist, face), point), normal), bary))| {
                for k in 0..dist.len() {
                    let r = c * CHUNK + k;
                    let (o, d) = ray_at(origins, directions, r);
                    match self.cast(o, d, min_distance, max_distance) {
                        Some(h) => {
                            dist[k] = h.t;
                            face[k] = h.face as i64;
                            point[k] = add(o, scale(d, h.t));
                            normal[k] = self.normals[h.face as usize];
                            bary[k] = [h.u, h.v];
                        }
                        None => {
                            dist[k] = f64::INFINITY;
                            face[k] = -1;
                            point[k] = [f64::NAN; 3];
                            normal[k] = [f64::NAN; 3];
                            bary[k] = [f64::NAN; 2];
                        }
                    }
                }
            });
        Ok(out)
    }

    /// Distance from each point (`(n, 3)` row-major) to the nearest point of the mesh's
    /// surface (its non-degenerate triangles), exact in `f64`, in parallel.
    ///
    /// Errors name `points`: a length not a multiple of 3, or NaN/inf coordinates.
    pub fn distance_batch(&self, points: &[f64]) -> Result<Vec<f64>> {
        if !points.len().is_multiple_of(3) {
            return Err(RaycastError::invalid(
                "points",
                "length is not a multiple of 3",
            ));
        }
        if points.iter().any(|x| !x.is_finite()) {
            return Err(RaycastError::invalid("points", "contains NaN or inf"));
        }
        let mut out = vec![0.0; points.len() / 3];
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, dist)| {
            for (k, d) in dist.iter_mut().enumerate() {
                let r = 3 * (c * CHUNK + k);
                let p = [points[r], points[r + 1], points[r + 2]];
                // a mesh has at least one triangle, so the nearest exists
                *d = self
                    .bvh
                    .nearest(p, f64::INFINITY)
                    .map_or(f64::INFINITY, |(_, d_sq)| d_sq.sqrt());
            }
        });
        Ok(out)
    }

    /// Any-hit for many rays in parallel: `true` where something lies within
    /// `[min_distance, max_distance]` (directions normalised).
    pub fn occluded_batch(
        &self,
        origins: &[f64],
        directions: &[f64],
        min_distance: f64,
        max_distance: f64,
    ) -> Result<Vec<bool>> {
        validate_rays(origins, directions, min_distance, max_distance)?;
        let mut out = vec![false; origins.len() / 3];
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, hit)| {
            for (k, h) in hit.iter_mut().enumerate() {
                let (o, d) = ray_at(origins, directions, c * CHUNK + k);
                *h = self.occluded(o, d, min_distance, max_distance);
            }
        });
        Ok(out)
    }
}

/// Ray `r` of validated arrays: origin and unit direction.
#[inline]
fn ray_at(origins: &[f64], directions: &[f64], r: usize) -> (Vec3, Vec3) {
    let o = [origins[3 * r], origins[3 * r + 1], origins[3 * r + 2]];
    let d = [
        directions[3 * r],
        directions[3 * r + 1],
        directions[3 * r + 2],
    ];
    (o, scale(d, 1.0 / norm(d)))
}

/// Check ray arrays (shapes, finiteness, non-zero directions, distance range).
fn validate_rays(
    origins: &[f64],
    directions: &[f64],
    min_distance: f64,
    max_distance: f64,
) -> Result<()> {
    if !origins.len().is_multiple_of(3) {
        return Err(RaycastError::invalid(
            "origins",
            "length is not a multiple of 3",
        ));
    }
    if !directions.len().is_multiple_of(3) {
        return Err(RaycastError::invalid(
            "directions",
            "length is not a multiple of 3",
        ));
    }
    if origins.len() != directions.len() {
        return Err(RaycastError::LengthMismatch {
            name: "directions",
            other: "origins",
            got: directions.len() / 3,
            expected: origins.len() / 3,
        });
    }
    if !(min_distance.is_finite() && min_distance >= 0.0) {
        return Err(RaycastError::invalid(
            "min_distance",
            format!("must be finite and >= 0, got {min_distance}"),
        ));
    }
    if !(max_distance >= min_distance) {
        return Err(RaycastError::invalid(
            "max_distance",
            format!("must be >= min_distance ({min_distance}), got {max_distance}"),
        ));
    }
    if let Some(i) = origins
        .chunks_exact(3)
        .position(|c| !is_finite3([c[0], c[1], c[2]]))
    {
        return Err(RaycastError::invalid(
            "origins",
            format!("row {i} contains NaN or inf"),
        ));
    }
    for (i, c) in directions.chunks_exact(3).enumerate() {
        let d = [c[0], c[1], c[2]];
        if !is_finite3(d) {
            return Err(RaycastError::invalid(
                "directions",
                format!("row {i} contains NaN or inf"),
            ));
        }
        let l = norm(d);
        if !(l > 0.0) || !l.is_finite() {
            return Err(RaycastError::invalid(
                "directions",
                format!("row {i} has zero (or non-representable) length"),
            ));
        }
    }
    Ok(())
}
