//! Primary visibility of a pinhole beam by z-buffer rasterisation, exact per ray.
//!
//! Equivalent to casting the beam's rays (pixel centres, edges inclusive, z-depth clipped to
//! `[near, far]`) but one pass over the triangles instead of a BVH descent per ray: each
//! triangle is clipped to `z >= near`, projected, and every pixel centre inside it gets the
//! exact depth of the ray through that centre on the triangle's plane (`z = k / (n . r)`), so
//! depths agree with [`crate::TriMesh::cast`] to rounding. The image is split in row bands that
//! rayon fills in parallel.

use rayon::prelude::*;

use crate::camera::{BeamKind, Camera};
use crate::geom::{cross, dot, sub, Affine, Vec3};
use crate::mesh::TriMesh;

/// Pinhole intrinsics of the beam grid (stride folded in) and its clip range.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Grid {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub rows: usize,
    pub cols: usize,
    pub near: f64,
    pub far: f64,
}

impl Grid {
    /// The grid of a pinhole beam (stride folded into the intrinsics); None for angular beams.
    pub fn of(camera: &Camera) -> Option<Grid> {
        match *camera.kind() {
            BeamKind::Pinhole {
                fx,
                fy,
                cx,
                cy,
                stride,
                ..
            } => {
                let s = stride as f64;
                Some(Grid {
                    fx: fx / s,
                    fy: fy / s,
                    cx: cx / s,
                    cy: cy / s,
                    rows: camera.rows(),
                    cols: camera.cols(),
                    near: camera.near(),
                    far: camera.far(),
                })
            }
            BeamKind::Angular { .. } => None,
        }
    }
}

/// Rasterised nearest hits: z-depth (`inf` = none), face and instance (`-1` = none).
pub(crate) struct Raster {
    pub depth: Vec<f64>,
    pub face: Vec<i64>,
    pub instance: Vec<i64>,
}

/// Number of row bands (rayon tasks); each draws the instances whose rows reach it.
const BANDS: usize = 8;

/// An instance transformed to the camera frame: vertices, their projections, row bounds.
struct Placed<'a> {
    mesh: &'a TriMesh,
    verts: Vec<Vec3>,
    /// `[u, v, z]` per vertex; `u, v` NaN behind `near`.
    proj: Vec<[f64; 3]>,
    /// Faces that may cover a pixel centre and their projected row span.
    live: Vec<(u32, f64, f64)>,
    /// Projected row range of the part in front of `near` (conservative), or None.
    rows: Option<(f64, f64)>,
}

fn place<'a>(mesh: &'a TriMesh, camera_from_mesh: &Affine, g: &Grid) -> Placed<'a> {
    let verts: Vec<Vec3> = mesh
        .vertices()
        .iter()
        .map(|&v| camera_from_mesh.point(v))
        .collect();
    let proj: Vec<[f64; 3]> = verts
        .iter()
        .map(|p| {
            if p[2] < g.near {
                [f64::NAN, f64::NAN, p[2]]
            } else {
                [g.fx * p[0] / p[2] + g.cx, g.fy * p[1] / p[2] + g.cy, p[2]]
            }
        })
        .collect();
    // Faces that can cover a pixel centre, with their row span (clipped ones: every row).
    let mut live = Vec::new();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let normals = mesh.normals();
    let (w, h) = (g.cols as f64 - 1.0, g.rows as f64 - 1.0);
    for (fi, f) in mesh.faces().iter().enumerate() {
        if normals[fi][0].is_nan() {
            continue; // degenerate: never hit, as in the BVH
        }
        let uv = [
            proj[f[0] as usize],
            proj[f[1] as usize],
            proj[f[2] as usize],
        ];
        let (z0, z1, z2) = (uv[0][2], uv[1][2], uv[2][2]);
        if z0 > g.far && z1 > g.far && z2 > g.far {
            continue;
        }
        if uv[0][1].is_nan() || uv[1][1].is_nan() || uv[2][1].is_nan() {
            if z0 >= g.near || z1 >= g.near || z2 >= g.near {
                live.push((fi as u32, f64::NEG_INFINITY, f64::INFINITY));
                lo = f64::NEG_INFINITY;
                hi = f64::INFINITY;
            }
            continue;
        }
        let vmin = uv[0][1].min(uv[1][1]).min(uv[2][1]).max(0.0);
        let vmax = uv[0][1].max(uv[1][1]).max(uv[2][1]).min(h);
        let umin = uv[0][0].min(uv[1][0]).min(uv[2][0]).max(0.0);
        let umax = uv[0][0].max(uv[1][0]).max(uv[2][0]).min(w);
        // Most triangles of fine meshes hold no pixel centre at all.
        if ceil(vmin) > floor(vmax) || ceil(umin) > floor(umax) {
            continue;
        }
        live.push((fi as u32, vmin, vmax));
        lo = lo.min(vmin);
        hi = hi.max(vmax);
    }
    Placed {
        mesh,
        verts,
        proj,
        live,
        rows: (lo <= hi).then_some((lo, hi)),
    }
}

/// `floor` without a libm call (the baseline x86-64 target has no SSE4.1 `roundsd`); exact for
/// |x| < 2^52, saturating beyond.
#[inline(always)]
fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

#[inline(always)]
fn ceil(x: f64) -> f64 {
    -floor(-x)
}

/// Clip triangle `t` to `z >= near`: a polygon of up to 4 vertices.
fn clip_near(t: [Vec3; 3], near: f64, out: &mut Vec<Vec3>) {
    out.clear();
    for k in 0..3 {
        let (a, b) = (t[k], t[(k + 1) % 3]);
        let (ina, inb) = (a[2] >= near, b[2] >= near);
        if ina {
            out.push(a);
        }
        if ina != inb {
            let s = (near - a[2]) / (b[2] - a[2]);
            out.push([a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), near]);
        }
    }
}

/// Band `r0..r1` of the z-buffer.
struct Band<'a> {
    r0: usize,
    r1: usize,
    depth: &'a mut [f64],
    face: &'a mut [i64],
    instance: &'a mut [i64],
}

impl Band<'_> {
    /// Fill the pixel centres of projected triangle `uv` on the plane `n . x = k`.
    #[allow(clippy::too_many_arguments)]
    fn fill(&mut self, g: &Grid, uv: [[f64; 2]; 3], n: Vec3, k: f64, face: i64, inst: i64) {
        let umin = uv[0][0].min(uv[1][0]).min(uv[2][0]);
        let umax = uv[0][0].max(uv[1][0]).max(uv[2][0]);
        let vmin = uv[0][1].min(uv[1][1]).min(uv[2][1]);
        let vmax = uv[0][1].max(uv[1][1]).max(uv[2][1]);
        let i0 = ceil(vmin).max(self.r0 as f64);
        let i1 = floor(vmax).min(self.r1 as f64 - 1.0);
        let j0 = ceil(umin).max(0.0);
        let j1 = floor(umax).min(g.cols as f64 - 1.0);
        if !(i0 <= i1 && j0 <= j1) {
            return;
        }
        let area = (uv[1][0] - uv[0][0]) * (uv[2][1] - uv[0][1])
            - (uv[1][1] - uv[0][1]) * (uv[2][0] - uv[0][0]);
        if area == 0.0 || !area.is_finite() {
            return;
        }
        let s = area.signum();
        // Edge k: E_k(x, y) = s * ((b - a) x (p - a)) >= 0 inside (inclusive), linear in x.
        let edges = [(uv[0], uv[1]), (uv[1], uv[2]), (uv[2], uv[0])];
        let inside = |x: f64, y: f64| {
            edges
                .iter()
                .all(|(a, b)| s * ((b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])) >= 0.0)
        };
        for i in i0 as usize..=i1 as usize {
            let y = i as f64;
            // The row's span: intersect the three half-lines in x (small boxes: test directly).
            let (mut lo, mut hi) = (j0, j1);
            for (a, b) in edges.iter().filter(|_| j1 - j0 > 3.0) {
                let alpha = -s * (b[1] - a[1]);
                let beta = s * ((b[0] - a[0]) * (y - a[1]) + (b[1] - a[1]) * a[0]);
                if alpha > 0.0 {
                    lo = lo.max(ceil(-beta / alpha));
                } else if alpha < 0.0 {
                    hi = hi.min(floor(-beta / alpha));
                } else if beta < 0.0 {
                    hi = lo - 1.0;
                }
            }
            // Settle the ends by the direct test (the divisions round).
            while lo <= hi && !inside(lo, y) {
                lo += 1.0;
            }
            while hi >= lo && !inside(hi, y) {
                hi -= 1.0;
            }
            if lo > hi {
                continue;
            }
            let ry = (y - g.cy) / g.fy;
            let row = (i - self.r0) * g.cols;
            let (dn, n0) = (n[0] / g.fx, n[1] * ry + n[2] - n[0] * g.cx / g.fx);
            for j in lo as usize..=hi as usize {
                let z = k / (dn * j as f64 + n0);
                let p = row + j;
                if z >= g.near && z <= g.far && z < self.depth[p] {
                    self.depth[p] = z;
                    self.face[p] = face;
                    self.instance[p] = inst;
                }
            }
        }
    }

    fn draw(&mut self, g: &Grid, placed: &Placed<'_>, inst: i64, poly: &mut Vec<Vec3>) {
        let (lo, hi) = match placed.rows {
            Some(r) => r,
            None => return,
        };
        if hi < self.r0 as f64 - 1.0 || lo > self.r1 as f64 {
            return;
        }
        let (r0, r1) = (self.r0 as f64 - 1.0, self.r1 as f64);
        let faces = placed.mesh.faces();
        for &(fi, vmin, vmax) in &placed.live {
            if vmax < r0 || vmin > r1 {
                continue;
            }
            let f = faces[fi as usize];
            let (a, b, c) = (f[0] as usize, f[1] as usize, f[2] as usize);
            let (pa, pb, pc) = (placed.proj[a], placed.proj[b], placed.proj[c]);
            let uv = [[pa[0], pa[1]], [pb[0], pb[1]], [pc[0], pc[1]]];
            let all_front = vmin.is_finite();
            let t = [placed.verts[a], placed.verts[b], placed.verts[c]];
            let n = cross(sub(t[1], t[0]), sub(t[2], t[0]));
            let k = dot(n, t[0]);
            if all_front {
                self.fill(g, uv, n, k, fi as i64, inst);
                continue;
            }
            if t.iter().all(|p| p[2] < g.near) {
                continue;
            }
            clip_near(t, g.near, poly);
            let uv: Vec<[f64; 2]> = poly
                .iter()
                .map(|p| [g.fx * p[0] / p[2] + g.cx, g.fy * p[1] / p[2] + g.cy])
                .collect();
            for m in 1..uv.len() - 1 {
                self.fill(g, [uv[0], uv[m], uv[m + 1]], n, k, fi as i64, inst);
            }
        }
    }
}

/// `vec![value; n]`, written in parallel: a frame's megabytes of fresh pages fault in on every
/// thread instead of one.
pub(crate) fn filled<T: Copy + Send + Sync>(value: T, n: usize) -> Vec<T> {
    let mut v = Vec::new();
    rayon::iter::repeat_n(value, n).collect_into_vec(&mut v);
    v
}

/// Rasterise `meshes[k]` at `camera_from_mesh[k]`; instance ids are `ids[k]`.
pub(crate) fn rasterize(
    g: &Grid,
    meshes: &[&TriMesh],
    camera_from_mesh: &[Affine],
    ids: &[i64],
) -> Raster {
    let placed: Vec<Placed> = meshes
        .par_iter()
        .zip(camera_from_mesh.par_iter())
        .map(|(m, p)| place(m, p, g))
        .collect();
    let n = g.rows * g.cols;
    let mut out = Raster {
        depth: filled(f64::INFINITY, n),
        face: filled(-1i64, n),
        instance: filled(-1i64, n),
    };
    let band_rows = g.rows.div_ceil(BANDS).max(1);
    let chunk = band_rows * g.cols;
    out.depth
        .par_chunks_mut(chunk)
        .zip(out.face.par_chunks_mut(chunk))
        .zip(out.instance.par_chunks_mut(chunk))
        .enumerate()
        .for_each(|(b, ((depth, face), instance))| {
            let r0 = b * band_rows;
            let mut band = Band {
                r0,
                r1: r0 + depth.len() / g.cols,
                depth,
                face,
                instance,
            };
            let mut poly = Vec::with_capacity(4);
            for (p, &id) in placed.iter().zip(ids) {
                band.draw(g, p, id, &mut poly);
            }
        });
    out
}
