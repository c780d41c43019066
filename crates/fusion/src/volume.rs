//! The dense TSDF volume: integration (KinectFusion Eq. 6-11) and ray casting (Sec. 3.4).
//!
//! Dense rather than voxel-hashed: an in-hand object is bounded by its estimated box (GPIS box
//! plus a margin, at most ~30 cm on a side), so a dense grid at 2 mm is at most a few tens of MB,
//! gives O(1) lookups without hashing, and lets integration run over contiguous x-slices in
//! parallel. The memory bound ([`VolumeOptions::max_bytes`]) turns a mis-sized box into an error.

use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;

use crate::camera::{DepthQuads, Pinhole};
use crate::error::{FusionError, Result};

/// Bytes per voxel: an `f32` TSDF value and an `f32` weight.
pub const BYTES_PER_VOXEL: u128 = 8;

/// Largest depth step between neighbouring pixels, in pixel footprints, that integration
/// accepts as one surface (tan 80 degrees: steeper is grazing or an occlusion edge).
const MAX_SLOPE: f64 = 5.7;

/// Voxels of a column whose projection is tested against the frame's depth bounds at once.
const INTEGRATE_CHUNK: usize = 16;

/// `log2` of the edge of an occupancy block (8 voxels), see [`TsdfVolume::march`].
const BLOCK_SHIFT: u32 = 3;
/// Edge of an occupancy block, voxels.
const BLOCK: usize = 1 << BLOCK_SHIFT;

/// Settings of a [`TsdfVolume`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VolumeOptions {
    /// Voxel edge, metres.
    pub voxel_size: f64,
    /// Truncation distance, metres (a few voxels).
    pub truncation: f64,
    /// Cap of the per-voxel weight (running average over at most this many frames).
    pub max_weight: f32,
    /// Memory bound of the grid, bytes; a bigger volume fails at construction.
    pub max_bytes: u64,
}

impl Default for VolumeOptions {
    fn default() -> Self {
        VolumeOptions {
            voxel_size: 0.002,
            truncation: 0.008,
            max_weight: 64.0,
            max_bytes: 256 << 20,
        }
    }
}

/// A dense TSDF grid in the object frame. Voxel `(i, j, k)` is centred at
/// `origin + voxel_size * (i, j, k)`; storage is C order over `(nx, ny, nz)`.
#[derive(Debug, Clone)]
pub struct TsdfVolume {
    origin: Vector3<f64>,
    dims: [usize; 3],
    opts: VolumeOptions,
    /// Signed distance divided by the truncation, in [-1, 1]; 1 where never observed.
    tsdf: Vec<f32>,
    /// Integration weight; 0 = never observed.
    weight: Vec<f32>,
    /// Which blocks of `BLOCK`^3 voxels the ray cast may not skip (see [`TsdfVolume::march`]).
    occupancy: Occupancy,
}

/// A voxel is *occupied* when it is observed (`weight > 0`) and its value is not exactly 1:
/// the only voxels at which [`TsdfVolume::march`] does anything but step `free_step` on.
/// Block `b = (bx, by, bz)` covers voxels `BLOCK b ..= BLOCK b + BLOCK - 1` on each axis; its
/// *apron* is that range widened by one voxel each side (clipped to the grid). `blocks[b]` is
/// set whenever some voxel of b's apron is occupied (possibly also when none is: integration
/// never clears a flag, so a voxel that returns to exactly 1 leaves it set; that costs speed,
/// not correctness).
#[derive(Debug, Clone)]
struct Occupancy {
    /// Blocks per axis, `ceil(dims / BLOCK)`.
    nb: [usize; 3],
    /// C order over `nb`.
    blocks: Vec<bool>,
    /// Per x-slice `i`, C order over `(by, bz)`: set when a voxel `(i, j, k)` with `j` in the
    /// apron of `by` and `k` in the apron of `bz` is occupied. `blocks` is the OR of this
    /// over the slices of each block's x-apron.
    slices: Vec<bool>,
    /// Smallest and largest block index per axis over the set blocks; `None`: none set.
    bounds: Option<([usize; 3], [usize; 3])>,
}

/// Blocks whose apron holds voxel `v` of an axis with `nb` blocks: `lo..=hi`.
#[inline]
fn apron_blocks(v: usize, nb: usize) -> (usize, usize) {
    (
        v.saturating_sub(1) >> BLOCK_SHIFT,
        ((v + 1) >> BLOCK_SHIFT).min(nb - 1),
    )
}

impl Occupancy {
    fn new(dims: [usize; 3]) -> Self {
        let nb = dims.map(|n| n.div_ceil(BLOCK));
        Occupancy {
            nb,
            blocks: vec![false; nb[0] * nb[1] * nb[2]],
            slices: vec![false; dims[0] * nb[1] * nb[2]],
            bounds: None,
        }
    }

    /// `blocks` and `bounds` from `slices`.
    fn update_blocks(&mut self, nx: usize) {
        let [nbx, nby, nbz] = self.nb;
        let plane = nby * nbz;
        let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
        for bx in 0..nbx {
            let (i0, i1) = (
                (bx * BLOCK).saturating_sub(1),
                (bx * BLOCK + BLOCK).min(nx - 1),
            );
            let out = &mut self.blocks[bx * plane..(bx + 1) * plane];
            out.fill(false);
            for i in i0..=i1 {
                for (o, &s) in out.iter_mut().zip(&self.slices[i * plane..(i + 1) * plane]) {
                    *o |= s;
                }
            }
            for (q, &set) in out.iter().enumerate() {
                if set {
                    for (a, b) in [bx, q / nbz, q % nbz].into_iter().enumerate() {
                        lo[a] = lo[a].min(b);
                        hi[a] = hi[a].max(b);
                    }
                }
            }
        }
        self.bounds = (lo[0] != usize::MAX).then_some((lo, hi));
    }
}

/// Predicted model surface seen from a camera (row-major `height x width`).
#[derive(Debug, Clone)]
pub struct Prediction {
    /// z-depth of the surface, metres; `inf` where a ray misses the model.
    pub depth: Vec<f64>,
    /// Surface points in the object frame (valid where `depth` is finite).
    pub points_in_object: Vec<Vector3<f64>>,
    /// Outward unit normals in the object frame (valid where `depth` is finite).
    pub normals_in_object: Vec<Vector3<f64>>,
}

/// `round(x)` (half away from zero, as `f64::round`) as an index if it is in `0..n`, without
/// libm's `round` call: `round(x)` is in `0..n` exactly when `-0.5 < x < n - 0.5`.
#[inline]
fn round_index(x: f64, n: usize) -> Option<usize> {
    if !(x > -0.5 && x < n as f64 - 0.5) {
        return None;
    }
    let t = x as i64; // toward zero: 0 on (-0.5, 0)
                      // `x - t` is exact; ties go up, away from zero (x >= 0 here when the fraction is >= 0.5).
    Some(t as usize + usize::from(x - t as f64 >= 0.5))
}

/// The voxels of one grid column (`p0 + k step`, camera frame) that can project into the
/// bounding box of a frame's sampleable quads in front of its far limit: each bound is a half
/// space, linear in `k` once multiplied by `z > 0`, so they cut the column to an interval. The
/// bounds are loosened (0.01 pixel, 1 um) and the interval widened by a voxel each side, far
/// beyond the rounding of this arithmetic: the per-voxel tests stay the exact ones.
struct ColumnCull {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    /// `u` of a sampleable point is in `[u[0], u[1])`.
    u: [f64; 2],
    /// `v` of a sampleable point is in `[v[0], v[1])`.
    v: [f64; 2],
    /// Largest camera z of a voxel that can be updated.
    z_far: f64,
    nz: usize,
}

impl ColumnCull {
    /// Inclusive `k` range of the column starting at `p0` (camera frame) with voxel step
    /// `step`; `None` if empty.
    fn range(&self, p0: &Vector3<f64>, step: &Vector3<f64>) -> Option<(usize, usize)> {
        const PIX: f64 = 0.01;
        let (mut lo, mut hi) = (0.0f64, (self.nz - 1) as f64);
        // keep a + b k >= 0
        let mut keep = |a: f64, b: f64| {
            if b > 0.0 {
                lo = lo.max(-a / b);
            } else if b < 0.0 {
                hi = hi.min(-a / b);
            } else if !(a >= 0.0) {
                hi = f64::NEG_INFINITY;
            }
        };
        // z >= 0 (the exact test is z > 1e-9) and z <= z_far
        keep(p0.z, step.z);
        keep(self.z_far + 1e-6 - p0.z, -step.z);
        // u >= u0 - PIX: fx x + (cx - u0 + PIX) z >= 0; u <= u1 + PIX likewise.
        let (u0, u1) = (self.u[0] - PIX, self.u[1] + PIX);
        keep(
            self.fx * p0.x + (self.cx - u0) * p0.z,
            self.fx * step.x + (self.cx - u0) * step.z,
        );
        keep(
            -self.fx * p0.x + (u1 - self.cx) * p0.z,
            -self.fx * step.x + (u1 - self.cx) * step.z,
        );
        let (v0, v1) = (self.v[0] - PIX, self.v[1] + PIX);
        keep(
            self.fy * p0.y + (self.cy - v0) * p0.z,
            self.fy * step.y + (self.cy - v0) * step.z,
        );
        keep(
            -self.fy * p0.y + (v1 - self.cy) * p0.z,
            -self.fy * step.y + (v1 - self.cy) * step.z,
        );
        if !(lo <= hi) {
            return None;
        }
        let k_lo = (lo.floor() - 1.0).max(0.0) as usize;
        let k_hi = ((hi.ceil() + 1.0).min((self.nz - 1) as f64)) as usize;
        (k_lo <= k_hi).then_some((k_lo, k_hi))
    }
}

impl TsdfVolume {
    /// A volume covering the box `[lower, upper]` (object frame, metres).
    pub fn new(lower: [f64; 3], upper: [f64; 3], opts: VolumeOptions) -> Result<Self> {
        let v = opts.voxel_size;
        if !(v > 0.0 && v.is_finite()) {
            return Err(FusionError::invalid(
                "voxel_size",
                format!("must be finite and > 0, got {v}"),
            ));
        }
        if !(opts.truncation >= v && opts.truncation.is_finite()) {
            return Err(FusionError::invalid(
                "truncation",
                format!(
                    "must be finite and >= voxel_size ({v}), got {}",
                    opts.truncation
                ),
            ));
        }
        if !(opts.max_weight >= 1.0) {
            return Err(FusionError::invalid("max_weight", "must be >= 1"));
        }
        let mut dims = [0usize; 3];
        for a in 0..3 {
            let ext = upper[a] - lower[a];
            if !(lower[a].is_finite() && upper[a].is_finite() && ext > 0.0) {
                return Err(FusionError::invalid(
                    "bounds",
                    format!("need finite lower < upper on every axis, got {lower:?}, {upper:?}"),
                ));
            }
            let n = (ext / v).ceil() + 1.0;
            if n > 1e7 {
                return Err(Self::too_large([usize::MAX; 3], u128::MAX, opts.max_bytes));
            }
            dims[a] = n as usize;
        }
        let n = dims.iter().map(|&d| d as u128).product::<u128>();
        let bytes = n * BYTES_PER_VOXEL;
        if bytes > opts.max_bytes as u128 {
            return Err(Self::too_large(dims, bytes, opts.max_bytes));
        }
        Ok(TsdfVolume {
            origin: Vector3::from(lower),
            dims,
            opts,
            tsdf: vec![1.0; n as usize],
            weight: vec![0.0; n as usize],
            occupancy: Occupancy::new(dims),
        })
    }

    fn too_large(dims: [usize; 3], bytes: u128, limit: u64) -> FusionError {
        FusionError::VolumeTooLarge {
            dims,
            bytes,
            limit,
            setting: "max_volume_bytes",
        }
    }

    /// Grid size `(nx, ny, nz)`.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }
    /// Centre of voxel `(0, 0, 0)` in the object frame.
    pub fn origin(&self) -> [f64; 3] {
        self.origin.into()
    }
    /// The volume's settings.
    pub fn options(&self) -> VolumeOptions {
        self.opts
    }
    /// TSDF values (signed distance / truncation, C order over `dims`).
    pub fn tsdf(&self) -> &[f32] {
        &self.tsdf
    }
    /// Weights (C order over `dims`, 0 = unobserved).
    pub fn weights(&self) -> &[f32] {
        &self.weight
    }
    /// Number of voxels with weight > 0.
    pub fn n_observed(&self) -> usize {
        self.weight.par_iter().filter(|&&w| w > 0.0).count()
    }

    /// Fuse one z-depth frame (row-major `height x width`, metres; non-finite or <= 0 invalid)
    /// seen from `camera_from_object`. Returns the number of voxels updated.
    ///
    /// Projective TSDF (KinectFusion): each voxel centre is projected to its nearest pixel, its
    /// signed distance is `depth - z`, voxels more than the truncation behind the surface are
    /// left alone, and the value is a weight-capped running average.
    pub fn integrate(
        &mut self,
        depth: &[f64],
        cam: &Pinhole,
        camera_from_object: &Isometry3<f64>,
    ) -> Result<usize> {
        cam.check_depth(depth, "depth")?;
        let quads = DepthQuads::new(depth, cam, MAX_SLOPE);
        if !quads.any_valid() {
            return Err(FusionError::invalid(
                "depth",
                "no valid pixels (all NaN, inf or <= 0)",
            ));
        }
        let [_, ny, nz] = self.dims;
        let (v, trunc, wmax) = (
            self.opts.voxel_size,
            self.opts.truncation,
            self.opts.max_weight,
        );
        let Some([u_lo, u_hi, v_lo, v_hi]) = quads.bbox() else {
            return Ok(0);
        };
        // A voxel farther than this behind every depth is left alone (sdf < -trunc).
        let z_far = quads.max_depth() + trunc;
        let rot = camera_from_object.rotation.to_rotation_matrix();
        let step_k = rot * Vector3::new(0.0, 0.0, v);
        let origin = self.origin;
        let cull = ColumnCull {
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
            u: [u_lo as f64, u_hi as f64 + 1.0],
            v: [v_lo as f64, v_hi as f64 + 1.0],
            z_far,
            nz,
        };
        let [_, nby, nbz] = self.occupancy.nb;
        let updated = self
            .tsdf
            .par_chunks_mut(ny * nz)
            .zip(self.weight.par_chunks_mut(ny * nz))
            .zip(self.occupancy.slices.par_chunks_mut(nby * nbz))
            .enumerate()
            .map(|(i, ((ts, ws), occ))| {
                let mut updated = 0usize;
                // z-blocks of this column whose apron holds a voxel this frame left occupied.
                let mut col = vec![false; nbz];
                for j in 0..ny {
                    let mut col_any = false;
                    let p0 = origin + Vector3::new(i as f64 * v, j as f64 * v, 0.0);
                    let mut pc = camera_from_object * Point3::from(p0);
                    let Some((k_lo, k_hi)) = cull.range(&pc.coords, &step_k) else {
                        continue;
                    };
                    // The same running sum as over the whole column, so that every voxel's
                    // camera-frame position is the same to the last bit.
                    for _ in 0..k_lo {
                        pc += step_k;
                    }
                    let (ts, ws) = (&mut ts[j * nz..(j + 1) * nz], &mut ws[j * nz..(j + 1) * nz]);
                    let mut start = quads.approx_uvz(&pc.coords);
                    for k0 in (k_lo..=k_hi).step_by(INTEGRATE_CHUNK) {
                        let n = INTEGRATE_CHUNK.min(k_hi + 1 - k0);
                        // Voxels k0..k0+n lie on the segment from here to voxel k0+n.
                        let end = quads.approx_uvz(&(pc + step_k * n as f64).coords);
                        let behind = quads.span_behind(&start, &end, trunc);
                        start = end;
                        if behind {
                            for _ in 0..n {
                                pc += step_k;
                            }
                            continue;
                        }
                        for k in k0..k0 + n {
                            let here = pc;
                            pc += step_k;
                            let Some(d) = quads.sample(&here.coords) else {
                                continue;
                            };
                            let sdf = d - here.z;
                            if sdf < -trunc {
                                continue;
                            }
                            let f = (sdf / trunc).min(1.0) as f32;
                            let w = ws[k];
                            let value = (ts[k] * w + f) / (w + 1.0);
                            ts[k] = value;
                            ws[k] = (w + 1.0).min(wmax);
                            updated += 1;
                            // The weight is now >= 1: occupied unless exactly 1.
                            if value != 1.0 {
                                let (lo, hi) = apron_blocks(k, nbz);
                                col[lo] = true;
                                col[hi] = true;
                                col_any = true;
                            }
                        }
                    }
                    if col_any {
                        let (lo, hi) = apron_blocks(j, nby);
                        for by in lo..=hi {
                            for (o, c) in occ[by * nbz..(by + 1) * nbz].iter_mut().zip(&col) {
                                *o |= *c;
                            }
                        }
                        col.fill(false);
                    }
                }
                updated
            })
            .sum::<usize>();
        if updated > 0 {
            self.occupancy.update_blocks(self.dims[0]);
        }
        Ok(updated)
    }

    #[inline]
    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.dims[1] + j) * self.dims[2] + k
    }

    /// Nearest-voxel value at a point in grid coordinates; `None` if outside or unobserved.
    #[inline]
    fn nearest(&self, g: &Vector3<f64>) -> Option<f32> {
        let mut c = [0usize; 3];
        for a in 0..3 {
            c[a] = round_index(g[a], self.dims[a])?;
        }
        let idx = self.index(c[0], c[1], c[2]);
        (self.weight[idx] > 0.0).then(|| self.tsdf[idx])
    }

    /// Trilinear value at a point in grid coordinates over its observed corners (weights
    /// renormalised); `None` unless they carry at least half of the trilinear weight. Requiring
    /// all 8 made every unobserved voxel (a dropped sensor pixel) a hole of 8 cells.
    #[inline]
    fn trilinear(&self, g: &Vector3<f64>) -> Option<f64> {
        let mut c = [0usize; 3];
        let mut f = [0.0f64; 3];
        for a in 0..3 {
            // `floor(x) >= 0 && floor(x) + 1 < n` is `0 <= x < n - 1` (NaN fails); for x >= 0
            // truncation is the floor and `x - floor(x)` is exact. libm's floor is a call.
            let x = g[a];
            if !(x >= 0.0 && x < (self.dims[a] - 1) as f64) {
                return None;
            }
            c[a] = x as i64 as usize;
            f[a] = x - c[a] as f64;
        }
        // The corners in the order (di, dj, dk) = 000, 001, ..., 111, each weight the product
        // x-factor * y-factor * z-factor: the arithmetic of the plain triple loop.
        let base = self.index(c[0], c[1], c[2]);
        let (si, sj) = (self.dims[1] * self.dims[2], self.dims[2]);
        let (ts, ws) = (
            &self.tsdf[base..base + si + sj + 2],
            &self.weight[base..base + si + sj + 2],
        );
        let fx = [1.0 - f[0], f[0]];
        let fy = [1.0 - f[1], f[1]];
        let fz = [1.0 - f[2], f[2]];
        let (mut acc, mut sum) = (0.0, 0.0);
        for corner in 0..8 {
            let (di, dj, dk) = (corner >> 2 & 1, corner >> 1 & 1, corner & 1);
            let idx = di * si + dj * sj + dk;
            if !(ws[idx] > 0.0) {
                continue;
            }
            let w = fx[di] * fy[dj] * fz[dk];
            acc += w * ts[idx] as f64;
            sum += w;
        }
        (sum >= 0.5).then(|| acc / sum)
    }

    /// Outward unit normal (TSDF gradient) at a point in grid coordinates.
    fn normal(&self, g: &Vector3<f64>) -> Option<Vector3<f64>> {
        let mut n = Vector3::zeros();
        for a in 0..3 {
            let mut e = Vector3::zeros();
            e[a] = 0.5;
            n[a] = self.trilinear(&(g + e))? - self.trilinear(&(g - e))?;
        }
        let len = n.norm();
        (len > 1e-12).then(|| n / len)
    }

    /// Cast one ray `o + t d` (grid coordinates; `t` in the caller's unit); first `+ -> -`
    /// zero crossing as `(t, point in grid coordinates)`.
    ///
    /// Samples `t0, t0 + s1, ...` from the box entry, each read at its nearest voxel: at an
    /// unobserved voxel or one of value exactly 1 (*free-like*) the step is `free_step`, else
    /// a step proportional to the value; the first sample <= 0 after a positive one is the hit.
    ///
    /// Empty-space skipping, exact: the result is bit for bit that of marching every sample
    /// (`march_every_sample` in the tests). (1) A free-like sample neither returns nor reads
    /// `prev`; it only steps `free_step` and sets `prev` to its own state. So in a run of
    /// consecutive free-like samples only the last one's state reaches the sample after the
    /// run, and the run's sample parameters are `t, t + free_step, ...` by the same float
    /// additions whether or not they are looked up. (2) A sample whose point lies in block
    /// b's region (`BLOCK b - 0.5 .. BLOCK b + BLOCK - 0.5` per axis, up to float error far
    /// below half a voxel) has its nearest voxel in b's apron; if b is not flagged, that
    /// voxel is not occupied (see [`Occupancy`], whose flags integration sets for every
    /// voxel it leaves occupied), so the sample is free-like. (3) [`Self::first_occupied`]
    /// returns the parameter `t_stop` where the ray enters the first flagged block at or
    /// after `t` (or `None`: no flagged block before `t1`), so every sample in `[t, t_stop)`
    /// is free-like by (2). Hence: add `free_step` up to the last sample below `t_stop`,
    /// look that one up as usual (it sets `prev` as the run's last sample would), and go on;
    /// with `None` no later sample can be a hit, and the full march also returns `None`.
    /// A surface is therefore never skipped: a hit is a sample <= 0, whose voxel is occupied
    /// and so its block flagged, and a flagged block is never skipped.
    fn march(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        dist_per_t: f64,
    ) -> Option<(f64, Vector3<f64>)> {
        let (t0, t1) = self.clip(o, d)?;
        // Step lengths in voxels, converted to `t`.
        let trunc_vox = self.opts.truncation / self.opts.voxel_size;
        // The step in unobserved and in free space (value 1): `0.8 * 1.0` is 0.8, so both are
        // this one quotient, computed once per ray instead of once per step.
        let free_step = (0.8 * trunc_vox).max(0.5) / dist_per_t;
        let inv_d = d.map(|x| 1.0 / x);
        let mut t = t0;
        let mut prev: Option<(f64, f32)> = None;
        // Whether `t` follows a free-like sample (or is the first): then skipping may start.
        let mut free = true;
        // Where the ray leaves the flagged block found last: before it, nothing to skip.
        let mut flagged_exit = f64::NEG_INFINITY;
        while t <= t1 {
            if free && t >= flagged_exit {
                let t_stop;
                (t_stop, flagged_exit) = self.first_occupied(o, d, &inv_d, t, t1)?;
                // The same additions as one step per sample; stop at the last sample < t_stop.
                loop {
                    let next = t + free_step;
                    if !(next < t_stop) {
                        break;
                    }
                    t = next;
                }
            }
            let g = o + d * t;
            match self.nearest(&g) {
                None => {
                    // Unobserved: any surface ahead has an observed band at least one
                    // truncation deep in front of it, so a step of 0.8 truncation cannot skip it.
                    prev = None;
                    t += free_step;
                    free = true;
                }
                Some(val) if val <= 0.0 => {
                    let (tp, vp) = prev?; // entered behind a surface: back face, no hit
                    let fp = self.trilinear(&(o + d * tp)).unwrap_or(vp as f64);
                    let fc = self.trilinear(&g).unwrap_or(val as f64);
                    let th = if fp - fc > 1e-12 {
                        tp + (t - tp) * fp / (fp - fc)
                    } else {
                        t
                    };
                    return Some((th, o + d * th));
                }
                Some(val) => {
                    prev = Some((t, val));
                    free = val == 1.0;
                    t += if free {
                        free_step
                    } else {
                        (0.8 * val as f64 * trunc_vox).max(0.5) / dist_per_t
                    };
                }
            }
        }
        None
    }

    /// The parameter range `[t0, t1]` (`t0 >= 0`) of the ray `o + t d` (grid coordinates)
    /// inside the grid's box of voxel centres.
    #[inline]
    fn clip(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, f64)> {
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for a in 0..3 {
            let hi = self.dims[a] as f64 - 1.0;
            if d[a].abs() < 1e-15 {
                if o[a] < 0.0 || o[a] > hi {
                    return None;
                }
                continue;
            }
            let (ta, tb) = ((0.0 - o[a]) / d[a], (hi - o[a]) / d[a]);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
        (t0 < t1).then_some((t0, t1))
    }

    /// Where the ray `o + t d` (grid coordinates) enters the first flagged block of the
    /// occupancy map at or after `t` (`t` itself if the point at `t` is in one) and where it
    /// leaves that block; `None` if it meets none before `t_end`. Float error in these
    /// parameters moves the points they stand for by far less than the apron's half voxel of
    /// slack (see [`Self::march`]).
    #[inline]
    fn first_occupied(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        inv_d: &Vector3<f64>,
        t: f64,
        t_end: f64,
    ) -> Option<(f64, f64)> {
        let occ = &self.occupancy;
        let (lo, hi) = occ.bounds?;
        let half = 0.5;
        let edge = BLOCK as f64;
        // Clip to the box of the flagged blocks' regions: outside it every block is unflagged.
        let (mut ta, mut tb) = (t, t_end);
        for a in 0..3 {
            let (bl, bh) = (lo[a] as f64 * edge - half, (hi[a] + 1) as f64 * edge - half);
            if d[a] == 0.0 {
                if !(o[a] >= bl && o[a] <= bh) {
                    return None;
                }
                continue;
            }
            let (sa, sb) = ((bl - o[a]) * inv_d[a], (bh - o[a]) * inv_d[a]);
            ta = ta.max(sa.min(sb));
            tb = tb.min(sa.max(sb));
        }
        if !(ta <= tb) {
            return None;
        }
        // Amanatides-Woo walk over the blocks from `ta`.
        let p = o + d * ta;
        let mut b = [0usize; 3];
        let mut t_next = [f64::INFINITY; 3];
        let mut t_delta = [f64::INFINITY; 3];
        let mut up = [false; 3];
        for a in 0..3 {
            // floor((p + 0.5) / BLOCK) clamped to lo..=hi; truncation is the floor for x >= 0.
            let x = (p[a] + half) * (1.0 / edge);
            b[a] = if !(x >= lo[a] as f64) {
                lo[a]
            } else if x >= hi[a] as f64 {
                hi[a]
            } else {
                x as usize
            };
            if d[a] > 0.0 {
                up[a] = true;
                t_next[a] = ((b[a] + 1) as f64 * edge - half - o[a]) * inv_d[a];
                t_delta[a] = edge * inv_d[a];
            } else if d[a] < 0.0 {
                t_next[a] = (b[a] as f64 * edge - half - o[a]) * inv_d[a];
                t_delta[a] = -edge * inv_d[a];
            }
        }
        let [_, nby, nbz] = occ.nb;
        let mut t_enter = ta;
        loop {
            let a = if t_next[0] <= t_next[1] {
                if t_next[0] <= t_next[2] {
                    0
                } else {
                    2
                }
            } else if t_next[1] <= t_next[2] {
                1
            } else {
                2
            };
            if occ.blocks[(b[0] * nby + b[1]) * nbz + b[2]] {
                return Some((t_enter, t_next[a]));
            }
            t_enter = t_next[a];
            if !(t_enter <= tb) {
                return None;
            }
            if up[a] {
                if b[a] == hi[a] {
                    return None;
                }
                b[a] += 1;
            } else {
                if b[a] == lo[a] {
                    return None;
                }
                b[a] -= 1;
            }
            t_next[a] += t_delta[a];
        }
    }

    /// Predict the model's depth and normals in `cam` seen from `camera_from_object`.
    pub fn raycast(&self, cam: &Pinhole, camera_from_object: &Isometry3<f64>) -> Prediction {
        let n = cam.width * cam.height;
        let mut depth = vec![f64::INFINITY; n];
        let mut points = vec![Vector3::zeros(); n];
        let mut normals = vec![Vector3::zeros(); n];
        self.cast_window(
            cam,
            camera_from_object,
            &mut depth,
            &mut points,
            &mut normals,
            |p, n| (p, n),
        );
        Prediction {
            depth,
            points_in_object: points,
            normals_in_object: normals,
        }
    }

    /// [`TsdfVolume::raycast`] into the caller's row-major buffers, with the normals rotated into
    /// the camera frame: `depth` (`inf` where a ray misses), `points_in_object` and
    /// `normals_in_camera` (zero where a ray misses), each `width * height` long. Every element
    /// is written, so the buffers need no initialisation; the points are the same as
    /// [`TsdfVolume::raycast`]'s to the bit.
    ///
    /// Errors name the buffer whose length is not `width * height`.
    pub fn raycast_into(
        &self,
        cam: &Pinhole,
        camera_from_object: &Isometry3<f64>,
        depth: &mut [f64],
        points_in_object: &mut [[f64; 3]],
        normals_in_camera: &mut [[f64; 3]],
    ) -> Result<()> {
        let n = cam.width * cam.height;
        for (name, len) in [
            ("depth", depth.len()),
            ("points_in_object", points_in_object.len()),
            ("normals_in_camera", normals_in_camera.len()),
        ] {
            if len != n {
                return Err(FusionError::invalid(
                    name,
                    format!("{len} pixels for a {}x{} camera", cam.width, cam.height),
                ));
            }
        }
        // Cleared in parallel (fresh buffers fault their pages in on every thread).
        depth.par_iter_mut().for_each(|d| *d = f64::INFINITY);
        points_in_object.par_iter_mut().for_each(|p| *p = [0.0; 3]);
        normals_in_camera.par_iter_mut().for_each(|p| *p = [0.0; 3]);
        let rot = camera_from_object.rotation.to_rotation_matrix();
        self.cast_window(
            cam,
            camera_from_object,
            depth,
            points_in_object,
            normals_in_camera,
            |p, nrm| (p.into(), (rot * nrm).into()),
        );
        Ok(())
    }

    /// Cast the pixels of the window that can hit the model into pre-filled buffers; `put`
    /// maps a hit's (object-frame point, object-frame normal) to the stored values.
    fn cast_window<P: Send, N: Send>(
        &self,
        cam: &Pinhole,
        camera_from_object: &Isometry3<f64>,
        depth: &mut [f64],
        points: &mut [P],
        normals: &mut [N],
        put: impl Fn(Vector3<f64>, Vector3<f64>) -> (P, N) + Sync,
    ) {
        let caster = RayCaster::new(self, cam, camera_from_object);
        // Pixels outside the window miss (see `RayCaster::window`): cast only the window.
        let ([u0, u1], [v0, v1]) = caster.window();
        let rows = v0 * cam.width..v1 * cam.width;
        depth[rows.clone()]
            .par_chunks_mut(cam.width)
            .zip(points[rows.clone()].par_chunks_mut(cam.width))
            .zip(normals[rows].par_chunks_mut(cam.width))
            .enumerate()
            .for_each(|(r, ((dr, pr), nr))| {
                let r = r + v0;
                for u in u0..u1 {
                    if let Some((t, p, nrm)) = caster.cast(u, r) {
                        dr[u] = t;
                        (pr[u], nr[u]) = put(p, nrm);
                    }
                }
            });
    }
}

/// Ray casting of one volume into one camera, pixel by pixel: [`RayCaster::cast`] of a pixel is
/// what [`TsdfVolume::raycast`] puts there, so a caller that needs a few pixels (ICP's
/// association) can cast only those.
pub(crate) struct RayCaster<'a> {
    vol: &'a TsdfVolume,
    cam: Pinhole,
    /// Camera centre in grid coordinates.
    o: Vector3<f64>,
    rot: nalgebra::UnitQuaternion<f64>,
    inv_v: f64,
    camera_from_object: Isometry3<f64>,
}

impl<'a> RayCaster<'a> {
    pub(crate) fn new(
        vol: &'a TsdfVolume,
        cam: &Pinhole,
        camera_from_object: &Isometry3<f64>,
    ) -> Self {
        let object_from_camera = camera_from_object.inverse();
        let inv_v = 1.0 / vol.opts.voxel_size;
        RayCaster {
            vol,
            cam: *cam,
            o: (object_from_camera.translation.vector - vol.origin) * inv_v,
            rot: object_from_camera.rotation,
            inv_v,
            camera_from_object: *camera_from_object,
        }
    }

    /// Pixel ranges `u0..u1`, `v0..v1` outside which every ray misses: the bounding box, one
    /// pixel wider, of the projection of the box of flagged blocks (clipped to the grid).
    /// A ray that hits meets a flagged block inside the grid (see [`TsdfVolume::march`]) at
    /// a point `p` of z-depth `t >= 0`, and its pixel is `p`'s projection; with every corner
    /// of that convex box in front of the camera, the projections of its points lie in the
    /// convex hull of the corners' projections. The whole image if a corner is not in front
    /// (z <= 1 um); empty ranges if no block is flagged.
    pub(crate) fn window(&self) -> ([usize; 2], [usize; 2]) {
        let (w, h) = (self.cam.width, self.cam.height);
        let Some((lo, hi)) = self.vol.occupancy.bounds else {
            return ([0, 0], [0, 0]);
        };
        let edge = BLOCK as f64;
        let (mut gl, mut gh) = ([0.0; 3], [0.0; 3]);
        for a in 0..3 {
            gl[a] = (lo[a] as f64 * edge - 0.5).max(0.0);
            gh[a] = ((hi[a] + 1) as f64 * edge - 0.5).min(self.vol.dims[a] as f64 - 1.0);
        }
        let (mut umin, mut umax, mut vmin, mut vmax) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for corner in 0..8 {
            let g = Vector3::from_fn(|a, _| if corner >> a & 1 == 1 { gh[a] } else { gl[a] });
            let p = self.vol.origin + g * self.vol.opts.voxel_size;
            let c = self.camera_from_object * Point3::from(p);
            if !(c.z > 1e-6) {
                return ([0, w], [0, h]);
            }
            let (u, v) = (
                self.cam.fx * c.x / c.z + self.cam.cx,
                self.cam.fy * c.y / c.z + self.cam.cy,
            );
            umin = umin.min(u);
            umax = umax.max(u);
            vmin = vmin.min(v);
            vmax = vmax.max(v);
        }
        // Pixel x is cast at x; keep floor(min) - 1 ..= ceil(max) + 1, clipped to the image.
        let range = |a: f64, b: f64, n: usize| -> [usize; 2] {
            let lo = (a.floor() - 1.0).clamp(0.0, n as f64) as usize;
            let hi = (b.ceil() + 2.0).clamp(0.0, n as f64) as usize;
            [lo, hi.max(lo)]
        };
        (range(umin, umax, w), range(vmin, vmax, h))
    }

    /// `(z-depth, point in object, outward normal in object)` of pixel `(u, v)`, if its ray
    /// hits the model.
    #[inline]
    pub(crate) fn cast(&self, u: usize, v: usize) -> Option<(f64, Vector3<f64>, Vector3<f64>)> {
        let ray = self.cam.ray(u as f64, v as f64);
        // Rays are parameterised by z-depth.
        let d = self.rot * ray * self.inv_v; // grid units per metre of z-depth
        let (t, g) = self.vol.march(&self.o, &d, d.norm())?;
        let nrm = self.vol.normal(&g)?;
        Some((t, self.vol.origin + g * self.vol.opts.voxel_size, nrm))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere_depth(cam: &Pinhole, centre: Vector3<f64>, radius: f64) -> Vec<f64> {
        let mut out = vec![f64::INFINITY; cam.width * cam.height];
        for v in 0..cam.height {
            for u in 0..cam.width {
                let ray = cam.ray(u as f64, v as f64);
                let (a, b, c) = (
                    ray.dot(&ray),
                    -2.0 * ray.dot(&centre),
                    centre.dot(&centre) - radius * radius,
                );
                let disc = b * b - 4.0 * a * c;
                if disc >= 0.0 {
                    out[v * cam.width + u] = (-b - disc.sqrt()) / (2.0 * a);
                }
            }
        }
        out
    }

    #[test]
    fn sphere_integrate_and_raycast_agree_with_truth() {
        let cam = Pinhole::new(200.0, 200.0, 80.0, 60.0, 160, 120).unwrap();
        let mut vol = TsdfVolume::new([-0.06; 3], [0.06; 3], VolumeOptions::default()).unwrap();
        let pose = Isometry3::translation(0.0, 0.0, 0.5);
        let depth = sphere_depth(&cam, Vector3::new(0.0, 0.0, 0.5), 0.05);
        assert!(vol.integrate(&depth, &cam, &pose).unwrap() > 0);
        let pred = vol.raycast(&cam, &pose);
        // Empty-space skipping changes nothing here either.
        assert!(assert_march_exact(&vol, &cam, &pose) > 500);
        let (mut n, mut bad_depth, mut bad_normal) = (0, 0, 0);
        for i in 0..depth.len() {
            if pred.depth[i].is_finite() && depth[i].is_finite() {
                let p = pred.points_in_object[i];
                // Only where the surface faces the camera (off the grazing silhouette rim).
                let view = (p - Vector3::new(0.0, 0.0, -0.5)).normalize();
                if -view.dot(&p.normalize()) < 0.5 {
                    continue;
                }
                bad_depth += usize::from((pred.depth[i] - depth[i]).abs() > 0.002);
                bad_depth += usize::from((p.norm() - 0.05).abs() > 0.002);
                let c = pred.normals_in_object[i].dot(&(p / p.norm()));
                bad_normal += usize::from(c < 0.9);
                n += 1;
            }
        }
        assert!(n > 500, "only {n} rays hit");
        assert!(
            bad_depth * 50 < n,
            "{bad_depth} of {n} depths off by > 1 voxel"
        );
        assert!(
            bad_normal * 50 < n,
            "{bad_normal} of {n} normals off by > 25 degrees"
        );
    }

    #[test]
    fn raycast_into_writes_every_pixel_and_rotates_the_normals() {
        let cam = Pinhole::new(200.0, 200.0, 80.0, 60.0, 160, 120).unwrap();
        let mut vol = TsdfVolume::new([-0.06; 3], [0.06; 3], VolumeOptions::default()).unwrap();
        let pose = Isometry3::translation(0.0, 0.0, 0.5);
        vol.integrate(
            &sphere_depth(&cam, Vector3::new(0.0, 0.0, 0.5), 0.05),
            &cam,
            &pose,
        )
        .unwrap();
        // Seen from a turned camera, into buffers full of garbage.
        let seen = Isometry3::new(
            Vector3::new(0.01, -0.005, 0.52),
            Vector3::new(0.2, -0.3, 0.4),
        );
        let pred = vol.raycast(&cam, &seen);
        let n = cam.width * cam.height;
        let (mut d, mut p, mut nc) = (vec![7.0; n], vec![[7.0; 3]; n], vec![[7.0; 3]; n]);
        vol.raycast_into(&cam, &seen, &mut d, &mut p, &mut nc)
            .unwrap();
        let mut hits = 0;
        for i in 0..n {
            assert_eq!(d[i].to_bits(), pred.depth[i].to_bits(), "depth {i}");
            assert_eq!(
                p[i],
                <[f64; 3]>::from(pred.points_in_object[i]),
                "point {i}"
            );
            // The quaternion's own rotation, not the matrix the cast uses.
            let want = seen.rotation * pred.normals_in_object[i];
            let err = (Vector3::from(nc[i]) - want).norm();
            assert!(err < 1e-12, "normal {i} off by {err}");
            if d[i].is_finite() {
                hits += 1;
                // Outward normals face the camera: negative dot with the ray direction.
                let ray = cam.ray((i % cam.width) as f64, (i / cam.width) as f64);
                assert!(Vector3::from(nc[i]).dot(&ray) < 0.0, "pixel {i}");
            } else {
                assert_eq!((p[i], nc[i]), ([0.0; 3], [0.0; 3]), "miss {i}");
            }
        }
        assert!(hits > 500, "only {hits} hits");
        let err = vol
            .raycast_into(&cam, &seen, &mut d, &mut p[..n - 1], &mut nc)
            .unwrap_err();
        assert!(err.to_string().contains("`points_in_object`"), "{err}");
    }

    /// Deterministic pseudo-random numbers in [0, 1) (splitmix64).
    pub(crate) struct Rng(pub(crate) u64);
    impl Rng {
        pub(crate) fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        pub(crate) fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next()
        }
    }

    /// The straightforward integration the fast one must reproduce bit for bit: every voxel
    /// of every column, `Pinhole::sample_depth` per voxel.
    fn integrate_reference(
        vol: &mut TsdfVolume,
        depth: &[f64],
        cam: &Pinhole,
        camera_from_object: &Isometry3<f64>,
    ) -> usize {
        let [nx, ny, nz] = vol.dims;
        let (v, trunc, wmax) = (
            vol.opts.voxel_size,
            vol.opts.truncation,
            vol.opts.max_weight,
        );
        let step_k = camera_from_object.rotation.to_rotation_matrix() * Vector3::new(0.0, 0.0, v);
        let mut updated = 0;
        for i in 0..nx {
            for j in 0..ny {
                let p0 = vol.origin + Vector3::new(i as f64 * v, j as f64 * v, 0.0);
                let mut pc = camera_from_object * Point3::from(p0);
                for k in 0..nz {
                    if k > 0 {
                        pc += step_k;
                    }
                    let Some(d) = cam.sample_depth(depth, &pc.coords, MAX_SLOPE) else {
                        continue;
                    };
                    let sdf = d - pc.z;
                    if sdf < -trunc {
                        continue;
                    }
                    let idx = vol.index(i, j, k);
                    let f = (sdf / trunc).min(1.0) as f32;
                    let w = vol.weight[idx];
                    vol.tsdf[idx] = (vol.tsdf[idx] * w + f) / (w + 1.0);
                    vol.weight[idx] = (w + 1.0).min(wmax);
                    updated += 1;
                }
            }
        }
        updated
    }

    /// A random frame: a sphere and a tilted plane behind it, depth noise, dropped pixels
    /// (scattered and in runs), depth steps and pixels with inf, 0 or negative depth.
    /// A random camera-from-object pose: translation within +-`half_xy` sideways and `z`
    /// ahead, rotation of up to 3 rad about a random axis; also returns the translation.
    fn random_pose(rng: &mut Rng, half_xy: f64, z: (f64, f64)) -> (Isometry3<f64>, Vector3<f64>) {
        let axis = Vector3::new(
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        );
        let t = Vector3::new(
            rng.range(-half_xy, half_xy),
            rng.range(-half_xy, half_xy),
            rng.range(z.0, z.1),
        );
        (Isometry3::new(t, axis * rng.range(0.0, 3.0)), t)
    }

    fn random_frame(rng: &mut Rng, cam: &Pinhole, centre: Vector3<f64>) -> Vec<f64> {
        let mut depth = sphere_depth(cam, centre, rng.range(0.02, 0.06));
        let (tilt_u, tilt_v) = (rng.range(-2e-3, 2e-3), rng.range(-2e-3, 2e-3));
        let (drop, run) = (rng.range(0.0, 0.3), rng.range(0.0, 0.02));
        let mut dropping = 0;
        for v in 0..cam.height {
            for u in 0..cam.width {
                let d = &mut depth[v * cam.width + u];
                if !d.is_finite() && rng.next() < 0.7 {
                    // background plane
                    *d = centre.z + 0.04 + tilt_u * u as f64 + tilt_v * v as f64;
                }
                *d += rng.range(-5e-4, 5e-4);
                if rng.next() < run {
                    dropping = (rng.next() * 12.0) as usize;
                }
                let x = rng.next();
                if dropping > 0 || x < drop {
                    dropping = dropping.saturating_sub(1);
                    *d = [f64::NAN, f64::INFINITY, 0.0, -0.3][(rng.next() * 4.0) as usize];
                } else if x < drop + 0.01 {
                    *d += rng.range(-0.05, 0.05); // a depth step
                }
            }
        }
        depth
    }

    #[test]
    fn fast_integration_is_the_reference_bit_for_bit() {
        let mut rng = Rng(7);
        for case in 0..12 {
            let (w, h) = (
                [64, 80, 2, 33][case % 4],
                [48, 60, 2, 1 + case % 3 * 20][case % 4],
            );
            let f = rng.range(40.0, 120.0);
            let cam = Pinhole::new(
                f,
                f * rng.range(0.9, 1.1),
                w as f64 / 2.0 + rng.range(-5.0, 5.0),
                h as f64 / 2.0 + rng.range(-5.0, 5.0),
                w,
                h,
            )
            .unwrap();
            let opts = VolumeOptions {
                voxel_size: rng.range(0.002, 0.006),
                truncation: rng.range(0.008, 0.02),
                max_weight: [64.0, 3.0][case % 2],
                ..Default::default()
            };
            let mut fast =
                TsdfVolume::new([-0.07, -0.06, -0.05], [0.06, 0.07, 0.08], opts).unwrap();
            let mut slow = fast.clone();
            for _ in 0..4 {
                // The camera 0.1-0.5 m away looking roughly at the volume; sometimes so close
                // or so far off-axis that part of the volume is behind it or outside the image.
                let (pose, t) = random_pose(&mut rng, 0.08, (0.03, 0.5));
                let depth = random_frame(&mut rng, &cam, Vector3::new(0.0, 0.0, t.z));
                let a = fast.integrate(&depth, &cam, &pose);
                if !depth.iter().any(|d| d.is_finite() && *d > 0.0) {
                    assert!(a.is_err());
                    continue;
                }
                let b = integrate_reference(&mut slow, &depth, &cam, &pose);
                assert_eq!(a.unwrap(), b, "case {case}: voxels updated");
            }
            assert!(
                fast.n_observed() > 0 || case % 4 >= 2,
                "case {case}: nothing observed"
            );
            for (x, y) in fast.tsdf.iter().zip(&slow.tsdf) {
                assert_eq!(x.to_bits(), y.to_bits(), "case {case}: tsdf");
            }
            for (x, y) in fast.weight.iter().zip(&slow.weight) {
                assert_eq!(x.to_bits(), y.to_bits(), "case {case}: weight");
            }
        }
    }

    #[test]
    fn fast_rounding_is_libm_rounding() {
        let mut rng = Rng(11);
        let n = 57;
        let special = [
            -0.5,
            -0.49999999999999994,
            -0.0,
            0.0,
            0.49999999999999994,
            0.5,
            1.5,
            2.5,
            55.5,
            56.49999999999999,
            56.5,
            57.0,
            1e300,
            -1e300,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            0.5000000000000001,
            -0.5000000000000001,
        ];
        let xs = special
            .into_iter()
            .chain((0..100_000).map(|_| rng.range(-3.0, 60.0)));
        for x in xs {
            let r = x.round();
            let want = (r >= 0.0 && r < n as f64).then_some(r as usize);
            assert_eq!(round_index(x, n), want, "round {x}");
        }
        let vol = TsdfVolume::new([0.0; 3], [0.01, 0.02, 0.03], VolumeOptions::default()).unwrap();
        let mut vol = vol;
        for (i, t) in vol.tsdf.iter_mut().enumerate() {
            *t = (i as f32 * 0.37).sin();
        }
        for (i, w) in vol.weight.iter_mut().enumerate() {
            *w = if i % 7 == 3 {
                0.0
            } else {
                1.0 + (i % 5) as f32
            };
        }
        for _ in 0..100_000 {
            let g = Vector3::new(
                rng.range(-1.0, 8.0),
                rng.range(-1.0, 13.0),
                rng.range(-1.0, 18.0),
            );
            let g = if rng.next() < 0.1 {
                g.map(f64::round)
            } else {
                g
            };
            // reference: libm floor
            let mut c = [0usize; 3];
            let mut f = [0.0; 3];
            let mut inside = true;
            for a in 0..3 {
                let x = g[a].floor();
                inside &= x >= 0.0 && x + 1.0 < vol.dims[a] as f64;
                c[a] = x.max(0.0) as usize;
                f[a] = g[a] - x;
            }
            let want = inside.then(|| {
                let (mut acc, mut sum) = (0.0, 0.0);
                for corner in 0..8 {
                    let (di, dj, dk) = (corner >> 2 & 1, corner >> 1 & 1, corner & 1);
                    let idx = vol.index(c[0] + di, c[1] + dj, c[2] + dk);
                    if vol.weight[idx] > 0.0 {
                        let w = (if di == 1 { f[0] } else { 1.0 - f[0] })
                            * (if dj == 1 { f[1] } else { 1.0 - f[1] })
                            * (if dk == 1 { f[2] } else { 1.0 - f[2] });
                        acc += w * vol.tsdf[idx] as f64;
                        sum += w;
                    }
                }
                (sum >= 0.5).then(|| acc / sum)
            });
            assert_eq!(
                vol.trilinear(&g).map(f64::to_bits),
                want.flatten().map(f64::to_bits)
            );
        }
    }

    /// The ray march before empty-space skipping: every sample looked up.
    fn march_every_sample(
        vol: &TsdfVolume,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        dist_per_t: f64,
    ) -> Option<(f64, Vector3<f64>)> {
        let (t0, t1) = vol.clip(o, d)?;
        let trunc_vox = vol.opts.truncation / vol.opts.voxel_size;
        let free_step = (0.8 * trunc_vox).max(0.5) / dist_per_t;
        let mut t = t0;
        let mut prev: Option<(f64, f32)> = None;
        while t <= t1 {
            let g = o + d * t;
            match vol.nearest(&g) {
                None => {
                    prev = None;
                    t += free_step;
                }
                Some(val) if val <= 0.0 => {
                    let (tp, vp) = prev?;
                    let fp = vol.trilinear(&(o + d * tp)).unwrap_or(vp as f64);
                    let fc = vol.trilinear(&g).unwrap_or(val as f64);
                    let th = if fp - fc > 1e-12 {
                        tp + (t - tp) * fp / (fp - fc)
                    } else {
                        t
                    };
                    return Some((th, o + d * th));
                }
                Some(val) => {
                    prev = Some((t, val));
                    t += if val == 1.0 {
                        free_step
                    } else {
                        (0.8 * val as f64 * trunc_vox).max(0.5) / dist_per_t
                    };
                }
            }
        }
        None
    }

    /// The occupancy map computed from scratch: the flags of exactly the blocks whose apron
    /// holds an occupied voxel.
    fn occupancy_from_scratch(vol: &TsdfVolume) -> Occupancy {
        let mut occ = Occupancy::new(vol.dims);
        let [nx, ny, nz] = vol.dims;
        let [_, nby, nbz] = occ.nb;
        for i in 0..nx {
            for j in 0..ny {
                for k in 0..nz {
                    let idx = vol.index(i, j, k);
                    if vol.weight[idx] > 0.0 && vol.tsdf[idx] != 1.0 {
                        let (y0, y1) = apron_blocks(j, nby);
                        let (z0, z1) = apron_blocks(k, nbz);
                        for by in y0..=y1 {
                            for bz in z0..=z1 {
                                occ.slices[(i * nby + by) * nbz + bz] = true;
                            }
                        }
                    }
                }
            }
        }
        occ.update_blocks(nx);
        occ
    }

    /// Every pixel of `cam` at `pose`: the skipping march against the full one, bit for bit.
    /// Returns the number of hits.
    fn assert_march_exact(vol: &TsdfVolume, cam: &Pinhole, pose: &Isometry3<f64>) -> usize {
        let caster = RayCaster::new(vol, cam, pose);
        let mut hits = 0;
        for v in 0..cam.height {
            for u in 0..cam.width {
                let d = caster.rot * cam.ray(u as f64, v as f64) * caster.inv_v;
                let fast = vol.march(&caster.o, &d, d.norm());
                let slow = march_every_sample(vol, &caster.o, &d, d.norm());
                let bits = |r: Option<(f64, Vector3<f64>)>| {
                    r.map(|(t, g)| [t, g.x, g.y, g.z].map(f64::to_bits))
                };
                assert_eq!(bits(fast), bits(slow), "pixel ({u}, {v})");
                hits += usize::from(slow.is_some());
            }
        }
        hits
    }

    /// A camera pose looking from `eye` (object frame) at `target`.
    /// A camera `r` from a random target within 3 cm of the origin, in a random direction,
    /// looking at it.
    fn random_view(rng: &mut Rng, r: f64) -> Isometry3<f64> {
        let dir = Vector3::new(
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        )
        .normalize();
        let target = Vector3::new(
            rng.range(-0.03, 0.03),
            rng.range(-0.03, 0.03),
            rng.range(-0.03, 0.03),
        );
        look_at(dir * r, target, rng)
    }

    fn look_at(eye: Vector3<f64>, target: Vector3<f64>, rng: &mut Rng) -> Isometry3<f64> {
        let up = Vector3::new(
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        );
        let object_from_camera = Isometry3::face_towards(
            &Point3::from(eye),
            &Point3::from(target),
            &(up + Vector3::new(0.0, 0.0, 1e-3)),
        );
        object_from_camera.inverse()
    }

    #[test]
    fn skipping_empty_blocks_is_the_full_march_bit_for_bit() {
        let mut rng = Rng(23);
        for case in 0..8 {
            let (w, h) = [(64, 48), (40, 30), (1, 1), (17, 9)][case % 4];
            let f = rng.range(30.0, 90.0);
            let cam = Pinhole::new(f, f, w as f64 / 2.0, h as f64 / 2.0, w, h).unwrap();
            let opts = VolumeOptions {
                voxel_size: rng.range(0.002, 0.005),
                truncation: rng.range(0.004, 0.02),
                ..Default::default()
            };
            let mut vol = TsdfVolume::new([-0.07, -0.06, -0.05], [0.06, 0.07, 0.08], opts).unwrap();
            // Integrated frames: the map as integration keeps it.
            for _ in 0..3 {
                let (pose, t) = random_pose(&mut rng, 0.03, (0.15, 0.4));
                let depth = random_frame(&mut rng, &cam, Vector3::new(0.0, 0.0, t.z));
                if depth.iter().any(|d| d.is_finite() && *d > 0.0) {
                    vol.integrate(&depth, &cam, &pose).unwrap();
                }
            }
            // The kept map flags at least the blocks it must.
            let exact = occupancy_from_scratch(&vol);
            for (b, (&kept, &want)) in vol.occupancy.blocks.iter().zip(&exact.blocks).enumerate() {
                assert!(kept || !want, "case {case}: block {b} not flagged");
            }
            let mut hits = 0;
            for _ in 0..6 {
                // Cameras outside, on the box surface and inside the volume.
                let r = [0.3, 0.1, 0.02][(rng.next() * 3.0) as usize];
                let pose = random_view(&mut rng, r);
                hits += assert_march_exact(&vol, &cam, &pose);
            }
            assert!(hits > 0 || w * h < 10, "case {case}: no ray hit");
        }
    }

    #[test]
    fn skipping_is_exact_on_scattered_voxels() {
        // Random sparse voxels of any value (<= 0, in (0, 1), exactly 1, > 1, NaN) in an
        // unobserved volume, the map computed from scratch: every flag the map could miss
        // would show as a pixel whose march differs.
        let mut rng = Rng(5);
        let cam = Pinhole::new(40.0, 40.0, 24.0, 18.0, 48, 36).unwrap();
        let mut hits = 0;
        for case in 0..6 {
            let mut vol = TsdfVolume::new([0.0; 3], [0.1, 0.08, 0.12], Default::default()).unwrap();
            let n = vol.tsdf.len();
            let density = [1e-3, 1e-2, 5e-2][case % 3];
            for _ in 0..((n as f64 * density) as usize).max(1) {
                let idx = (rng.next() * n as f64) as usize;
                vol.weight[idx] = 1.0 + (rng.next() * 3.0).floor() as f32;
                vol.tsdf[idx] = match (rng.next() * 6.0) as usize {
                    0 => rng.range(-1.0, 0.0) as f32,
                    1 | 2 => rng.range(0.0, 1.0) as f32,
                    3 => 1.0,
                    4 => 1.5,
                    _ => f32::NAN,
                };
            }
            // Voxels never observed but holding a value (weight 0): not occupied.
            for _ in 0..100 {
                let idx = (rng.next() * n as f64) as usize;
                if vol.weight[idx] == 0.0 {
                    vol.tsdf[idx] = -0.5;
                }
            }
            vol.occupancy = occupancy_from_scratch(&vol);
            for _ in 0..8 {
                let centre = Vector3::new(0.05, 0.04, 0.06);
                let dir = Vector3::new(
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                )
                .normalize();
                let eye = centre + dir * rng.range(0.0, 0.3);
                let target = centre + Vector3::new(rng.range(-0.02, 0.02), 0.0, 0.0);
                hits += assert_march_exact(&vol, &cam, &look_at(eye, target, &mut rng));
            }
        }
        assert!(hits > 20, "only {hits} rays hit");
    }

    #[test]
    fn the_pixel_window_drops_only_misses() {
        // The windowed ray cast against casting every pixel, bit for bit, from cameras far,
        // near, inside the volume and with the object partly behind them.
        let mut rng = Rng(31);
        let cam = Pinhole::new(60.0, 60.0, 40.0, 30.0, 80, 60).unwrap();
        let mut vol = TsdfVolume::new([-0.06; 3], [0.06; 3], VolumeOptions::default()).unwrap();
        let centre = Vector3::new(0.0, 0.0, 0.3);
        let depth = sphere_depth(&cam, centre, 0.03);
        for axis in [
            Vector3::zeros(),
            Vector3::new(0.0, 3.0, 0.0),
            Vector3::new(1.6, 0.0, 0.0),
        ] {
            let pose = Isometry3::new(Vector3::new(0.0, 0.0, 0.3), axis);
            vol.integrate(&depth, &cam, &pose).unwrap();
        }
        let (mut culled, mut hits) = (0, 0);
        for case in 0..24 {
            let r = [0.6, 0.25, 0.08, 0.02][case % 4];
            let pose = random_view(&mut rng, r);
            let caster = RayCaster::new(&vol, &cam, &pose);
            let ([u0, u1], [v0, v1]) = caster.window();
            culled += usize::from((u1 - u0) * (v1 - v0) < cam.width * cam.height);
            let pred = vol.raycast(&cam, &pose);
            for v in 0..cam.height {
                for u in 0..cam.width {
                    let i = v * cam.width + u;
                    let want = caster.cast(u, v);
                    let got = pred.depth[i].is_finite().then(|| {
                        (
                            pred.depth[i],
                            pred.points_in_object[i],
                            pred.normals_in_object[i],
                        )
                    });
                    let bits = |x: Option<(f64, Vector3<f64>, Vector3<f64>)>| {
                        x.map(|(t, p, n)| [t, p.x, p.y, p.z, n.x, n.y, n.z].map(f64::to_bits))
                    };
                    assert_eq!(bits(got), bits(want), "case {case}, pixel ({u}, {v})");
                    hits += usize::from(want.is_some());
                }
            }
        }
        assert!(culled > 4, "the window cut pixels in only {culled} cases");
        assert!(hits > 1000, "only {hits} hits");
    }

    #[test]
    fn empty_volume_casts_nothing() {
        let vol = TsdfVolume::new([-0.05; 3], [0.05; 3], Default::default()).unwrap();
        assert!(vol.occupancy.bounds.is_none());
        let cam = Pinhole::new(50.0, 50.0, 16.0, 12.0, 32, 24).unwrap();
        let pred = vol.raycast(&cam, &Isometry3::translation(0.0, 0.0, 0.3));
        assert!(pred.depth.iter().all(|d| d.is_infinite()));
    }

    #[test]
    fn memory_bound_is_an_error() {
        let opts = VolumeOptions {
            max_bytes: 1000,
            ..Default::default()
        };
        let e = TsdfVolume::new([0.0; 3], [0.1; 3], opts).unwrap_err();
        assert!(matches!(e, FusionError::VolumeTooLarge { .. }));
        assert!(e.to_string().contains("max_volume_bytes"));
    }
}
