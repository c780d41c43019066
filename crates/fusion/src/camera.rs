//! Pinhole intrinsics and pose conversion.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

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
