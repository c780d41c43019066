//! Pinhole intrinsics and pose conversion.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use crate::error::{FusionError, Result};

/// Pinhole intrinsics of a `height x width` depth image (pixel centres at integer coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

impl Pinhole {
    /// Checked constructor: focal lengths > 0, finite centre, non-empty image.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: usize, height: usize) -> Result<Self> {
        if !(fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite()) {
            return Err(FusionError::invalid(
                "intrinsics",
                format!("focal lengths must be finite and > 0, got fx={fx}, fy={fy}"),
            ));
        }
        if !(cx.is_finite() && cy.is_finite()) {
            return Err(FusionError::invalid(
                "intrinsics",
                "principal point must be finite",
            ));
        }
        if width == 0 || height == 0 {
            return Err(FusionError::invalid(
                "intrinsics",
                format!("image size must be >= 1, got {width}x{height}"),
            ));
        }
        Ok(Pinhole {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        })
    }

    /// The camera of every `stride`-th pixel: pixel `(u, v)` of the result is `(s u, s v)` here.
    pub fn subsampled(&self, stride: usize) -> Pinhole {
        let s = stride.max(1) as f64;
        Pinhole {
            fx: self.fx / s,
            fy: self.fy / s,
            cx: self.cx / s,
            cy: self.cy / s,
            width: self.width.div_ceil(stride.max(1)),
            height: self.height.div_ceil(stride.max(1)),
        }
    }

    /// Ray through pixel `(u, v)` scaled to unit z: the point at z-depth `d` is `d * ray`.
    #[inline]
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Nearest pixel `(u, v)` of a camera-frame point, if it is in front and inside the image.
    #[inline]
    pub fn project(&self, p: &Vector3<f64>) -> Option<(usize, usize)> {
        if !(p.z > 1e-9) {
            return None;
        }
        let u = (self.fx * p.x / p.z + self.cx).round();
        let v = (self.fy * p.y / p.z + self.cy).round();
        if u >= 0.0 && v >= 0.0 && u < self.width as f64 && v < self.height as f64 {
            Some((u as usize, v as usize))
        } else {
            None
        }
    }

    /// Depth at a camera-frame point, bilinear between the 4 surrounding pixels (over the valid
    /// ones when some are dropped, see `sample_partial`). `None` unless they are on one surface seen at most ~75 degrees from face-on (their depths
    /// change by at most `max_slope` pixel footprints per pixel): grazing and silhouette measurements are
    /// the worst of a depth sensor and would bend the fused surface.
    #[inline]
    pub fn sample_depth(&self, depth: &[f64], p: &Vector3<f64>, max_slope: f64) -> Option<f64> {
        if !(p.z > 1e-9) {
            return None;
        }
        let u = self.fx * p.x / p.z + self.cx;
        let v = self.fy * p.y / p.z + self.cy;
        let (u0, v0) = (u.floor(), v.floor());
        if !(u0 >= 0.0
            && v0 >= 0.0
            && u0 + 1.0 < self.width as f64
            && v0 + 1.0 < self.height as f64)
        {
            return None;
        }
        let (fu, fv) = (u - u0, v - v0);
        let i = v0 as usize * self.width + u0 as usize;
        let q = [
            depth[i],
            depth[i + 1],
            depth[i + self.width],
            depth[i + self.width + 1],
        ];
        if !q.iter().all(|d| d.is_finite() && *d > 0.0) {
            return self.sample_partial(&q, fu, fv, max_slope);
        }
        let gu = (q[1] - q[0]).abs().max((q[3] - q[2]).abs()) * self.fx;
        let gv = (q[2] - q[0]).abs().max((q[3] - q[1]).abs()) * self.fy;
        if gu.hypot(gv) > max_slope * q[0] {
            return None;
        }
        let top = q[0] * (1.0 - fu) + q[1] * fu;
        let bottom = q[2] * (1.0 - fu) + q[3] * fu;
        Some(top * (1.0 - fv) + bottom * fv)
    }

    /// Bilinear depth over the valid ones of the 4 pixels `q` (weights renormalised), `None`
    /// unless they carry at least half of the bilinear weight and span one surface (depths
    /// within `max_slope` footprints per pixel of each other). A structured-light sensor drops
    /// scattered pixels inside surfaces; demanding all 4 turns every dropped pixel into a hole
    /// of 4 cells (and 8 voxel corners downstream), which left a single frame's TSDF with a
    /// third of its surface.
    fn sample_partial(&self, q: &[f64; 4], fu: f64, fv: f64, max_slope: f64) -> Option<f64> {
        let w = [
            (1.0 - fu) * (1.0 - fv),
            fu * (1.0 - fv),
            (1.0 - fu) * fv,
            fu * fv,
        ];
        let (mut acc, mut sum) = (0.0, 0.0);
        let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
        for (d, wi) in q.iter().zip(w) {
            if d.is_finite() && *d > 0.0 {
                acc += wi * d;
                sum += wi;
                lo = lo.min(*d);
                hi = hi.max(*d);
            }
        }
        if !(sum >= 0.5) || (hi - lo) * self.fx.max(self.fy) > max_slope * lo {
            return None;
        }
        Some(acc / sum)
    }

    pub(crate) fn check_depth(&self, depth: &[f64], name: &'static str) -> Result<()> {
        if depth.len() != self.width * self.height {
            return Err(FusionError::invalid(
                name,
                format!(
                    "has {} pixels, expected {}x{} from the intrinsics",
                    depth.len(),
                    self.height,
                    self.width
                ),
            ));
        }
        Ok(())
    }
}

/// Quad code of [`DepthQuads`]: no depth can be sampled in this quad.
const QUAD_REJECT: u8 = 0;
/// Quad code of [`DepthQuads`]: all 4 pixels valid and on one surface (plain bilinear).
const QUAD_FULL: u8 = 16;
/// Edge of the tiles of [`DepthQuads`]'s depth bounds, in quads.
const QUAD_TILE: usize = 8;

/// A depth frame prepared for many [`Pinhole::sample_depth`] calls: the validity and slope
/// tests of each 2x2 pixel quad depend only on its 4 depths, not on where in the quad the point
/// falls, so they are made once per quad instead of once per voxel. [`DepthQuads::sample`]
/// returns exactly (bit for bit) what `sample_depth` returns.
pub(crate) struct DepthQuads<'a> {
    depth: &'a [f64],
    cam: Pinhole,
    /// Per quad (index `v0 * width + u0` of its top-left pixel): `QUAD_REJECT`, `QUAD_FULL`, or
    /// the 4-bit mask of its valid pixels (a partial quad whose valid depths span one surface;
    /// whether they carry half of the bilinear weight depends on the point).
    code: Vec<u8>,
    /// Whether any pixel is valid.
    any_valid: bool,
    /// `(width - 1, height - 1)` as floats: the quads' extent.
    quads_wh: [f64; 2],
    /// Tiles per row of `tile_max`.
    tiles_w: usize,
    /// Per tile of `QUAD_TILE x QUAD_TILE` quads, the largest valid depth of its sampleable
    /// quads (`-inf`: none).
    tile_max: Vec<f64>,
    /// Inclusive bounds `[u_lo, u_hi, v_lo, v_hi]` of the quads that are not rejected.
    bbox: Option<[usize; 4]>,
    /// Largest valid depth (every sample is a convex combination of valid depths).
    max_depth: f64,
}

/// `d.is_finite() && d > 0.0`, in two comparisons (NaN fails both).
#[inline]
fn valid_depth(d: f64) -> bool {
    d > 0.0 && d < f64::INFINITY
}

/// `hypot(gu, gv) > limit` as `f64::hypot` decides it, without calling it unless the two sides
/// are within 1e-9 of each other (libm's hypot costs tens of nanoseconds).
#[inline]
fn hypot_exceeds(gu: f64, gv: f64, limit: f64) -> bool {
    let (h2, l2) = (gu * gu + gv * gv, limit * limit);
    if l2 > 1e-200 && l2 < 1e200 && h2 < 1e200 {
        if h2 > l2 * (1.0 + 1e-9) {
            return true;
        }
        if h2 < l2 * (1.0 - 1e-9) {
            return false;
        }
    }
    gu.hypot(gv) > limit
}

impl<'a> DepthQuads<'a> {
    /// Classify every quad of `depth` (already checked to match `cam`).
    pub(crate) fn new(depth: &'a [f64], cam: &Pinhole, max_slope: f64) -> Self {
        let (w, h) = (cam.width, cam.height);
        let (qw, qh) = (w.saturating_sub(1), h.saturating_sub(1));
        let (tw, th) = (qw.div_ceil(QUAD_TILE), qh.div_ceil(QUAD_TILE));
        let mut code = vec![QUAD_REJECT; w * h];
        let mut tile_max = vec![f64::NEG_INFINITY; tw * th];
        let fmax = cam.fx.max(cam.fy);
        // (bounds of the sampleable quads, their largest depth), whether any pixel is valid
        type Found = (Option<([usize; 4], f64)>, bool);
        let merge = |a: Found, b: Found| {
            let boxes = match (a.0, b.0) {
                (Some((a, da)), Some((b, db))) => Some((
                    [
                        a[0].min(b[0]),
                        a[1].max(b[1]),
                        a[2].min(b[2]),
                        a[3].max(b[3]),
                    ],
                    da.max(db),
                )),
                (a, None) => a,
                (None, b) => b,
            };
            (boxes, a.1 || b.1)
        };
        let found = code
            .par_chunks_mut(w * QUAD_TILE)
            .zip(tile_max.par_chunks_mut(tw.max(1)))
            .enumerate()
            .map(|(ty, (rows, tiles))| {
                let (mut any, mut boxes) = (false, None);
                let valid_row = |v: usize, out: &mut [u8]| {
                    for (o, d) in out.iter_mut().zip(&depth[v * w..(v + 1) * w]) {
                        *o = u8::from(valid_depth(*d));
                    }
                };
                let (mut top, mut bottom, mut masks) = (vec![0u8; w], vec![0u8; w], vec![0u8; qw]);
                if ty * QUAD_TILE < qh {
                    valid_row(ty * QUAD_TILE, &mut bottom);
                }
                for dv in 0..QUAD_TILE {
                    let v0 = ty * QUAD_TILE + dv;
                    if v0 >= qh {
                        break;
                    }
                    std::mem::swap(&mut top, &mut bottom);
                    valid_row(v0 + 1, &mut bottom);
                    let mut row_any = 0u8;
                    for (u0, m) in masks.iter_mut().enumerate() {
                        *m = top[u0] | top[u0 + 1] << 1 | bottom[u0] << 2 | bottom[u0 + 1] << 3;
                        row_any |= *m;
                    }
                    if row_any == 0 {
                        continue;
                    }
                    any = true;
                    let (mut lo_u, mut hi_u, mut row_max) = (usize::MAX, 0, f64::NEG_INFINITY);
                    for (u0, &mask) in masks.iter().enumerate() {
                        if mask == 0 {
                            continue;
                        }
                        let i = v0 * w + u0;
                        let q = [depth[i], depth[i + 1], depth[i + w], depth[i + w + 1]];
                        let c = if mask == 15 {
                            let gu = (q[1] - q[0]).abs().max((q[3] - q[2]).abs()) * cam.fx;
                            let gv = (q[2] - q[0]).abs().max((q[3] - q[1]).abs()) * cam.fy;
                            if hypot_exceeds(gu, gv, max_slope * q[0]) {
                                QUAD_REJECT
                            } else {
                                QUAD_FULL
                            }
                        } else {
                            // The span test of `sample_partial`: it does not depend on the point.
                            let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
                            for (b, d) in q.iter().enumerate() {
                                if mask >> b & 1 == 1 {
                                    lo = lo.min(*d);
                                    hi = hi.max(*d);
                                }
                            }
                            if (hi - lo) * fmax > max_slope * lo {
                                QUAD_REJECT
                            } else {
                                mask
                            }
                        };
                        if c == QUAD_REJECT {
                            continue;
                        }
                        rows[dv * w + u0] = c;
                        let mut dmax = f64::NEG_INFINITY;
                        for b in 0..4 {
                            if mask >> b & 1 == 1 {
                                dmax = dmax.max(q[b]);
                            }
                        }
                        let t = &mut tiles[u0 / QUAD_TILE];
                        *t = t.max(dmax);
                        row_max = row_max.max(dmax);
                        lo_u = lo_u.min(u0);
                        hi_u = hi_u.max(u0);
                    }
                    if lo_u <= hi_u {
                        boxes = merge(
                            (boxes, false),
                            (Some(([lo_u, hi_u, v0, v0], row_max)), false),
                        )
                        .0;
                    }
                }
                (boxes, any)
            })
            .reduce(|| (None, false), merge);
        // Every pixel is in a quad unless the image is a single row or column.
        let any_valid = if qw > 0 && qh > 0 {
            found.1
        } else {
            depth.iter().any(|d| valid_depth(*d))
        };
        DepthQuads {
            depth,
            cam: *cam,
            code,
            any_valid,
            quads_wh: [qw as f64, qh as f64],
            tiles_w: tw,
            tile_max,
            bbox: found.0.map(|f| f.0),
            max_depth: found.0.map_or(f64::NEG_INFINITY, |f| f.1),
        }
    }

    /// Whether any pixel of the frame is valid (finite and > 0).
    pub(crate) fn any_valid(&self) -> bool {
        self.any_valid
    }

    /// Pixel coordinates and z of a camera-frame point, rounded differently from
    /// [`DepthQuads::sample`] (one division): for [`DepthQuads::span_behind`] only.
    #[inline]
    pub(crate) fn approx_uvz(&self, p: &Vector3<f64>) -> [f64; 3] {
        let r = 1.0 / p.z;
        [
            self.cam.fx * p.x * r + self.cam.cx,
            self.cam.fy * p.y * r + self.cam.cy,
            p.z,
        ]
    }

    /// Whether no point of the camera-frame segment between `a` and `b` (each `approx_uvz` of
    /// an end) can sample a depth that is within `behind` of it or farther: every sample there,
    /// if any, is more than `behind` in front of the point. Conservative (loosened by 0.01 pixel
    /// and 1 um; `false` when unsure).
    #[inline]
    pub(crate) fn span_behind(&self, a: &[f64; 3], b: &[f64; 3], behind: f64) -> bool {
        let z_min = a[2].min(b[2]);
        if !(z_min > 1e-3) {
            return false;
        }
        // The segment projects to the segment between the projected ends (z > 0).
        let (u_lo, u_hi) = (a[0].min(b[0]) - 0.01, a[0].max(b[0]) + 0.01);
        let (v_lo, v_hi) = (a[1].min(b[1]) - 0.01, a[1].max(b[1]) + 0.01);
        let (qw, qh) = (self.cam.width - 1, self.cam.height - 1);
        let [qw_f, qh_f] = self.quads_wh;
        if !(u_lo.is_finite() && u_hi.is_finite() && v_lo.is_finite() && v_hi.is_finite()) {
            return false;
        }
        if qw == 0 || qh == 0 || !(u_hi >= 0.0 && v_hi >= 0.0 && u_lo < qw_f && v_lo < qh_f) {
            return true; // nothing sampleable
        }
        let t_lo = |x: f64| (x.max(0.0) as i64 as usize) / QUAD_TILE;
        let t_hi = |x: f64, n: f64| (x.min(n - 1.0) as i64 as usize) / QUAD_TILE;
        let (tx0, tx1) = (t_lo(u_lo), t_hi(u_hi, qw_f));
        let mut m = f64::NEG_INFINITY;
        for ty in t_lo(v_lo)..=t_hi(v_hi, qh_f) {
            for &t in &self.tile_max[ty * self.tiles_w + tx0..=ty * self.tiles_w + tx1] {
                m = m.max(t);
            }
        }
        z_min - 1e-6 > m + behind
    }

    /// Inclusive bounds `[u_lo, u_hi, v_lo, v_hi]` of the quads where a depth can be sampled
    /// (`None`: nowhere).
    pub(crate) fn bbox(&self) -> Option<[usize; 4]> {
        self.bbox
    }

    /// Largest depth any sample can return.
    pub(crate) fn max_depth(&self) -> f64 {
        self.max_depth
    }

    /// Exactly `cam.sample_depth(depth, p, max_slope)` of the arguments of [`DepthQuads::new`].
    #[inline]
    pub(crate) fn sample(&self, p: &Vector3<f64>) -> Option<f64> {
        let cam = &self.cam;
        if !(p.z > 1e-9) {
            return None;
        }
        let u = cam.fx * p.x / p.z + cam.cx;
        let v = cam.fy * p.y / p.z + cam.cy;
        // `floor(u) >= 0 && floor(u) + 1 < width` is `0 <= u < width - 1` (NaN fails both).
        if !(u >= 0.0 && v >= 0.0 && u < self.quads_wh[0] && v < self.quads_wh[1]) {
            return None;
        }
        // u, v >= 0: truncation is the floor, and `u - floor(u)` is exact. (Through i64: one
        // instruction, where a saturating cast to usize is a dozen.)
        let (u0, v0) = (u as i64 as usize, v as i64 as usize);
        let (fu, fv) = (u - u0 as f64, v - v0 as f64);
        let i = v0 * cam.width + u0;
        let code = self.code[i];
        if code == QUAD_REJECT {
            return None;
        }
        let w = cam.width;
        let q = [
            self.depth[i],
            self.depth[i + 1],
            self.depth[i + w],
            self.depth[i + w + 1],
        ];
        if code == QUAD_FULL {
            let top = q[0] * (1.0 - fu) + q[1] * fu;
            let bottom = q[2] * (1.0 - fu) + q[3] * fu;
            return Some(top * (1.0 - fv) + bottom * fv);
        }
        // The arithmetic of `sample_partial`, in its order.
        let wt = [
            (1.0 - fu) * (1.0 - fv),
            fu * (1.0 - fv),
            (1.0 - fu) * fv,
            fu * fv,
        ];
        let (mut acc, mut sum) = (0.0, 0.0);
        for b in 0..4 {
            if code >> b & 1 == 1 {
                acc += wt[b] * q[b];
                sum += wt[b];
            }
        }
        if !(sum >= 0.5) {
            return None;
        }
        Some(acc / sum)
    }
}

/// A rigid pose from a row-major 4x4 matrix; rejects NaN, a wrong bottom row and a rotation block
/// that is not orthonormal (tolerance 1e-6).
pub fn isometry_from_rows(a: &[f64; 16], name: &'static str) -> Result<Isometry3<f64>> {
    if a.iter().any(|x| !x.is_finite()) {
        return Err(FusionError::invalid(name, "pose contains NaN or inf"));
    }
    let bottom = [a[12], a[13], a[14], a[15]];
    let off = (bottom[3] - 1.0).abs() + bottom[..3].iter().map(|x| x.abs()).sum::<f64>();
    if off > 1e-9 {
        return Err(FusionError::invalid(
            name,
            format!("bottom row of a pose must be [0, 0, 0, 1], got {bottom:?}"),
        ));
    }
    let r = Matrix3::new(a[0], a[1], a[2], a[4], a[5], a[6], a[8], a[9], a[10]);
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if !(err < 1e-6) || !(r.determinant() > 0.0) {
        return Err(FusionError::invalid(
            name,
            format!("rotation block is not a proper rotation (|R^T R - I| = {err:.2e})"),
        ));
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(
        Translation3::new(a[3], a[7], a[11]),
        q,
    ))
}

/// Row-major 4x4 matrix of a pose.
pub fn isometry_to_rows(t: &Isometry3<f64>) -> [f64; 16] {
    let m = t.to_homogeneous();
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[4 * r + c] = m[(r, c)];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// splitmix64 in [0, 1)
    fn rng(state: &mut u64) -> f64 {
        *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = *state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn hypot_test_matches_libm_hypot() {
        let mut s = 1;
        for _ in 0..200_000 {
            let (gu, gv) = (rng(&mut s) * 3.0, rng(&mut s) * 3.0);
            // limits at, just off and far from the hypotenuse, and extreme magnitudes
            let h = gu.hypot(gv);
            for limit in [
                h,
                h * (1.0 + 1e-16),
                h * (1.0 - 1e-16),
                h * 1.5,
                h * 0.5,
                0.0,
            ] {
                assert_eq!(hypot_exceeds(gu, gv, limit), h > limit, "{gu} {gv} {limit}");
            }
            let k = [1e-160, 1e160, 1e-300][(rng(&mut s) * 3.0) as usize];
            let (a, b) = (gu * k, gv * k);
            assert!(!hypot_exceeds(a, b, a.hypot(b)));
            assert_eq!(
                hypot_exceeds(a, b, a.hypot(b) * 0.99),
                a.hypot(b) > a.hypot(b) * 0.99
            );
        }
    }

    #[test]
    fn quad_table_sampling_is_sample_depth_bit_for_bit() {
        // Depths whose steps sit near the slope limit (5.7 footprints) and the partial quads'
        // span limit, with invalid pixels of every kind; points inside, on the edges of and
        // outside the image, and behind the camera.
        let mut s = 3;
        let max_slope = 5.7;
        let (mut n_full, mut n_partial, mut n_none) = (0, 0, 0);
        for case in 0..40 {
            let (w, h) = (
                1 + (rng(&mut s) * 30.0) as usize,
                1 + (rng(&mut s) * 20.0) as usize,
            );
            let f = 50.0 + rng(&mut s) * 100.0;
            let cam = Pinhole::new(
                f,
                f * (0.8 + 0.4 * rng(&mut s)),
                w as f64 / 2.0,
                h as f64 / 2.0,
                w,
                h,
            )
            .unwrap();
            let mut depth = vec![0.5; w * h];
            for i in 0..w * h {
                let step = max_slope * 0.5 / f * (0.7 + 0.6 * rng(&mut s));
                let left: f64 = if i % w > 0 { depth[i - 1] } else { 0.5 };
                let left = if left.is_finite() && left > 0.0 {
                    left
                } else {
                    0.5
                };
                depth[i] = left + if rng(&mut s) < 0.5 { step } else { -step * 0.3 };
                if rng(&mut s) < 0.2 {
                    depth[i] = [f64::NAN, f64::INFINITY, -1.0, 0.0][case % 4];
                }
            }
            let quads = DepthQuads::new(&depth, &cam, max_slope);
            assert_eq!(
                quads.any_valid(),
                depth.iter().any(|d| d.is_finite() && *d > 0.0)
            );
            for _ in 0..2000 {
                let (u, v) = (
                    rng(&mut s) * (w as f64 + 2.0) - 1.0,
                    rng(&mut s) * (h as f64 + 2.0) - 1.0,
                );
                let z = if rng(&mut s) < 0.05 {
                    -0.2
                } else {
                    0.2 + rng(&mut s)
                };
                let p = Vector3::new((u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z);
                let (a, b) = (quads.sample(&p), cam.sample_depth(&depth, &p, max_slope));
                assert_eq!(
                    a.map(f64::to_bits),
                    b.map(f64::to_bits),
                    "case {case} at {u}, {v}"
                );
                if let Some(d) = a {
                    assert!(d <= quads.max_depth());
                    let (u0, v0) = (u.floor() as usize, v.floor() as usize);
                    let [ul, uh, vl, vh] = quads.bbox().unwrap();
                    assert!(ul <= u0 && u0 <= uh && vl <= v0 && v0 <= vh);
                    let code = quads.code[v0 * w + u0];
                    n_full += usize::from(code == QUAD_FULL);
                    n_partial += usize::from(code != QUAD_FULL);
                } else {
                    n_none += 1;
                }
            }
        }
        assert!(
            n_full > 1000 && n_partial > 1000 && n_none > 1000,
            "{n_full} {n_partial} {n_none}"
        );
    }
}
