//! Nearest points of a fixed set to hits on a mesh, by face: for every face the few points that
//! can be nearest to some point of it, found once, so a hit looks at those instead of searching
//! a k-d tree (the planner maps ~100 hits per camera pose onto 256 GPIS candidates).

use rayon::prelude::*;

use crate::bvh::Tri;
use crate::error::Result;
use crate::geom::{dot, sub, Vec3};
use crate::kdtree::point_rows;
use crate::mesh::TriMesh;

/// Per face of one mesh, the indices (ascending) of the points of a set that can be nearest to
/// a point of the face: a point `c` is kept when its distance to the triangle is at most
/// `U = min over points of the farthest vertex distance` (plus a relative slack of 1e-9, for hit
/// points a rounding error off the triangle). The nearest point to any point `p` of the
/// triangle is within `U` of `p`, hence kept; [`FaceCandidates::nearest`] returns exactly what
/// [`crate::KdTree::nearest`] returns (the lowest index among exact ties).
#[derive(Clone, Debug)]
pub struct FaceCandidates {
    pts: Vec<Vec3>,
    offsets: Vec<u32>,
    items: Vec<u32>,
}

fn d2(a: Vec3, b: Vec3) -> f64 {
    let d = sub(a, b);
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Indices of the points that can be nearest to a point of triangle `(a, b, c)`.
fn shortlist(pts: &[Vec3], a: Vec3, b: Vec3, c: Vec3) -> Vec<u32> {
    let u = pts
        .iter()
        .map(|&q| d2(a, q).max(d2(b, q)).max(d2(c, q)))
        .fold(f64::INFINITY, f64::min);
    let ext = d2(a, b).max(d2(b, c)).max(d2(a, c)).sqrt();
    let lim = u.sqrt() * (1.0 + 1e-9) + 1e-9 * ext + 1e-300;
    let lim2 = lim * lim;
    let g = [
        (a[0] + b[0] + c[0]) / 3.0,
        (a[1] + b[1] + c[1]) / 3.0,
        (a[2] + b[2] + c[2]) / 3.0,
    ];
    let r = d2(a, g).max(d2(b, g)).max(d2(c, g)).sqrt() * (1.0 + 1e-9);
    let tri = Tri::new(a, b, c);
    let mut out = Vec::new();
    for (i, &q) in pts.iter().enumerate() {
        let dg = d2(q, g).sqrt();
        if dg - r > lim {
            continue; // even the triangle's bounding sphere is farther than the limit
        }
        let near = tri.closest_point(q);
        if dot(sub(near, q), sub(near, q)) <= lim2 {
            out.push(i as u32);
        }
    }
    out
}

impl FaceCandidates {
    /// Shortlists of `points` `(k, 3)` row-major for every face of `mesh`. Errors name `points`
    /// (empty, not `(k, 3)`, non-finite, more than 2^32).
    pub fn new(mesh: &TriMesh, points: &[f64]) -> Result<Self> {
        let pts = point_rows(points)?;
        let v = mesh.vertices();
        let lists: Vec<Vec<u32>> = mesh
            .faces()
            .par_iter()
            .map(|f| shortlist(&pts, v[f[0] as usize], v[f[1] as usize], v[f[2] as usize]))
            .collect();
        let mut offsets = Vec::with_capacity(lists.len() + 1);
        offsets.push(0u32);
        let mut items = Vec::new();
        for l in &lists {
            items.extend_from_slice(l);
            offsets.push(items.len() as u32);
        }
        Ok(FaceCandidates {
            pts,
            offsets,
            items,
        })
    }

    /// Number of faces (of the mesh the lists were built for).
    pub fn n_faces(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.pts.len()
    }

    /// Whether the point set is empty (never, by construction).
    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// Mean shortlist length.
    pub fn mean_shortlist(&self) -> f64 {
        self.items.len() as f64 / self.n_faces().max(1) as f64
    }

    /// Index of the point nearest to `p`, a point of face `face` (ties: the lower index).
    #[inline]
    pub fn nearest(&self, face: u32, p: Vec3) -> u32 {
        let (s, e) = (
            self.offsets[face as usize] as usize,
            self.offsets[face as usize + 1] as usize,
        );
        let mut best = (f64::INFINITY, u32::MAX);
        for &i in &self.items[s..e] {
            let d = d2(p, self.pts[i as usize]);
            if d < best.0 {
                best = (d, i);
            }
        }
        best.1
    }
}
