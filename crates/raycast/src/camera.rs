//! Camera beam model: a pinhole camera sampled with a pixel stride, or an explicit angular grid.
//!
//! Camera frame is OpenCV's: x right, y down, z forward (the optical axis). Each ray of the beam
//! has a unit direction `d` in the camera frame; a hit at ray parameter `t` (metres along `d`)
//! has z-depth `t * d.z`. `near` and `far` clip in z-depth, as a depth sensor's valid range.

use crate::error::{RaycastError, Result};
use crate::geom::{scale, Vec3};

/// How the beam's directions are laid out.
#[derive(Clone, Debug, PartialEq)]
pub enum BeamKind {
    /// Pinhole intrinsics; ray `(i, j)` passes through pixel `(u, v) = (j * stride, i * stride)`
    /// (pixel centres at integer coordinates, OpenCV).
    Pinhole {
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: usize,
        height: usize,
        stride: usize,
    },
    /// Ray `(i, j)` points along `(tan h[j], tan v[i], 1)`: `h` the horizontal angle about the
    /// camera y axis (positive towards +x), `v` the vertical angle (positive towards +y, down).
    Angular { h: Vec<f64>, v: Vec<f64> },
}

/// A bundle of rays from the camera centre, `rows x cols`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    kind: BeamKind,
    near: f64,
    far: f64,
    rows: usize,
    cols: usize,
    dirs: Vec<Vec3>,
}

/// A rectangle of rays `rows r0..r1`, `cols c0..c1` (half-open).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Footprint {
    pub r0: usize,
    pub r1: usize,
    pub c0: usize,
    pub c1: usize,
}

impl Footprint {
    /// Number of rays in the rectangle.
    pub fn len(&self) -> usize {
        (self.r1 - self.r0) * (self.c1 - self.c0)
    }

    /// Whether the rectangle is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether ray `(i, j)` is inside.
    #[inline]
    pub fn contains(&self, i: usize, j: usize) -> bool {
        i >= self.r0 && i < self.r1 && j >= self.c0 && j < self.c1
    }
}

fn check_range(near: f64, far: f64) -> Result<()> {
    if !(near.is_finite() && near >= 0.0) {
        return Err(RaycastError::invalid(
            "near",
            format!("must be finite and >= 0, got {near}"),
        ));
    }
    if !(far > near) {
        return Err(RaycastError::invalid(
            "far",
            format!("must be > near ({near}), got {far}"),
        ));
    }
    Ok(())
}

/// `d / |d|`, scaled first by its largest component so that huge but finite components do
/// not overflow the squared norm.
fn unit(d: Vec3) -> Vec3 {
    let m = d[0].abs().max(d[1].abs()).max(d[2].abs());
    let e = scale(d, 1.0 / m);
    let l = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
    scale(e, 1.0 / l)
}

impl Camera {
    /// A pinhole camera sampled every `stride` pixels: `ceil(height / stride)` rows by
    /// `ceil(width / stride)` columns.
    #[allow(clippy::too_many_arguments)]
    pub fn pinhole(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: usize,
        height: usize,
        stride: usize,
        near: f64,
        far: f64,
    ) -> Result<Self> {
        for (name, v) in [("fx", fx), ("fy", fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(RaycastError::invalid(
                    name,
                    format!("focal length must be finite and > 0, got {v}"),
                ));
            }
        }
        for (name, v) in [("cx", cx), ("cy", cy)] {
            if !v.is_finite() {
                return Err(RaycastError::invalid(
                    name,
                    format!("must be finite, got {v}"),
                ));
            }
        }
        if width == 0 {
            return Err(RaycastError::invalid("width", "must be >= 1"));
        }
        if height == 0 {
            return Err(RaycastError::invalid("height", "must be >= 1"));
        }
        if stride == 0 {
            return Err(RaycastError::invalid("stride", "must be >= 1"));
        }
        if width.saturating_mul(height) > 1 << 28 {
            return Err(RaycastError::invalid(
                "width",
                "image larger than 2^28 pixels",
            ));
        }
        check_range(near, far)?;
        // the ray directions ((u - cx) / fx, (v - cy) / fy, 1) must be finite at the corners
        for (name, f, c, n) in [("fx", fx, cx, width), ("fy", fy, cy, height)] {
            if !((n as f64 + c.abs()) / f).is_finite() {
                return Err(RaycastError::invalid(
                    name,
                    format!("focal length {f} is too small for the image (rays overflow)"),
                ));
            }
        }
        let rows = height.div_ceil(stride);
        let cols = width.div_ceil(stride);
        let mut dirs = Vec::with_capacity(rows * cols);
        for i in 0..rows {
            let v = (i * stride) as f64;
            for j in 0..cols {
                let u = (j * stride) as f64;
                dirs.push(unit([(u - cx) / fx, (v - cy) / fy, 1.0]));
            }
        }
        Ok(Camera {
            kind: BeamKind::Pinhole {
                fx,
                fy,
                cx,
                cy,
                width,
                height,
                stride,
            },
            near,
            far,
            rows,
            cols,
            dirs,
        })
    }

    /// An explicit angular grid (radians): `v.len()` rows by `h.len()` columns. Both lists must be
    /// strictly increasing and inside (-pi/2, pi/2).
    pub fn angular(h: Vec<f64>, v: Vec<f64>, near: f64, far: f64) -> Result<Self> {
        for (name, a) in [("horizontal_angles", &h), ("vertical_angles", &v)] {
            if a.is_empty() {
                return Err(RaycastError::invalid(name, "needs at least one angle"));
            }
            if a.iter()
                .any(|x| !(x.is_finite() && x.abs() < std::f64::consts::FRAC_PI_2))
            {
                return Err(RaycastError::invalid(
                    name,
                    "angles must be finite and inside (-pi/2, pi/2)",
                ));
            }
            if a.windows(2).any(|w| !(w[1] > w[0])) {
                return Err(RaycastError::invalid(
                    name,
                    "angles must be strictly increasing",
                ));
            }
        }
        if h.len().saturating_mul(v.len()) > 1 << 28 {
            return Err(RaycastError::invalid(
                "horizontal_angles",
                "grid larger than 2^28 rays",
            ));
        }
        check_range(near, far)?;
        let mut dirs = Vec::with_capacity(h.len() * v.len());
        for &b in &v {
            for &a in &h {
                dirs.push(unit([a.tan(), b.tan(), 1.0]));
            }
        }
        Ok(Camera {
            rows: v.len(),
            cols: h.len(),
            kind: BeamKind::Angular { h, v },
            near,
            far,
            dirs,
        })
    }

    /// The beam layout.
    pub fn kind(&self) -> &BeamKind {
        &self.kind
    }

    /// Rows of the beam.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns of the beam.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Near clip (z-depth, metres).
    pub fn near(&self) -> f64 {
        self.near
    }

    /// Far clip (z-depth, metres).
    pub fn far(&self) -> f64 {
        self.far
    }

    /// Unit ray directions in the camera frame, row-major `rows * cols`.
    pub fn directions(&self) -> &[Vec3] {
        &self.dirs
    }

    /// Ray-parameter interval `[tmin, tmax]` of ray `k` that maps to z-depth `[near, far]`.
    #[inline]
    pub fn t_range(&self, k: usize) -> (f64, f64) {
        let dz = self.dirs[k][2];
        (self.near / dz, self.far / dz)
    }

    /// The rectangle of rays that can hit anything inside the box whose 8 corners (in the camera
    /// frame, in [`crate::Aabb::corners`] order, i.e. an affine image of a box) are given,
    /// restricted to z-depth `[near, far]`. Conservative (one ray of margin); `None` when the
    /// box cannot be seen at all. The full beam when the box reaches the camera's plane.
    pub fn footprint(&self, corners: &[Vec3; 8]) -> Option<Footprint> {
        self.footprint_between(corners, self.near, self.far)
    }

    /// [`Camera::footprint`] for z-depths in `[z_near, z_far]` instead of `[near, far]`.
    pub fn footprint_between(
        &self,
        corners: &[Vec3; 8],
        z_near: f64,
        z_far: f64,
    ) -> Option<Footprint> {
        let full = Footprint {
            r0: 0,
            r1: self.rows,
            c0: 0,
            c1: self.cols,
        };
        if corners.iter().all(|c| c[2] < z_near) || corners.iter().all(|c| c[2] > z_far) {
            return None;
        }
        // The part of the box with z in [zlo, zhi] is the convex hull of its corners in that slab
        // and of the edge crossings with the two planes.
        let zlo = z_near.max(1e-9);
        if z_near < 1e-9 && corners.iter().any(|c| c[2] < zlo) {
            return Some(full);
        }
        let zhi = z_far;
        let mut pts: Vec<Vec3> = Vec::with_capacity(32);
        for c in corners {
            if c[2] >= zlo && c[2] <= zhi {
                pts.push(*c);
            }
        }
        for a in 0..8usize {
            for k in 0..3 {
                let b = a | (1 << k);
                if b == a {
                    continue;
                }
                let (pa, pb) = (corners[a], corners[b]);
                for plane in [zlo, zhi] {
                    let (da, db) = (pa[2] - plane, pb[2] - plane);
                    if (da < 0.0 && db > 0.0) || (da > 0.0 && db < 0.0) {
                        let s = da / (da - db);
                        pts.push([
                            pa[0] + s * (pb[0] - pa[0]),
                            pa[1] + s * (pb[1] - pa[1]),
                            plane,
                        ]);
                    }
                }
            }
        }
        if pts.is_empty() {
            return None;
        }
        let (mut xmin, mut xmax, mut ymin, mut ymax) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for p in &pts {
            let z = p[2].max(zlo);
            let (x, y) = (p[0] / z, p[1] / z);
            xmin = xmin.min(x);
            xmax = xmax.max(x);
            ymin = ymin.min(y);
            ymax = ymax.max(y);
        }
        let (c0, c1, r0, r1) = match &self.kind {
            BeamKind::Pinhole {
                fx,
                fy,
                cx,
                cy,
                stride,
                ..
            } => {
                let s = *stride as f64;
                let cols = index_range((fx * xmin + cx) / s, (fx * xmax + cx) / s, self.cols);
                let rows = index_range((fy * ymin + cy) / s, (fy * ymax + cy) / s, self.rows);
                (cols.0, cols.1, rows.0, rows.1)
            }
            BeamKind::Angular { h, v } => {
                let cols = angle_range(h, xmin.atan(), xmax.atan());
                let rows = angle_range(v, ymin.atan(), ymax.atan());
                (cols.0, cols.1, rows.0, rows.1)
            }
        };
        let fp = Footprint { r0, r1, c0, c1 };
        if fp.is_empty() {
            None
        } else {
            Some(fp)
        }
    }
}

/// Grid indices `k` with `lo <= k <= hi` (continuous grid coordinates), one index of margin,
/// clamped to `[0, n)`; half-open.
fn index_range(lo: f64, hi: f64, n: usize) -> (usize, usize) {
    let a = (lo.floor() - 1.0).max(0.0);
    let b = (hi.ceil() + 2.0).min(n as f64);
    if !(a < b) {
        return (0, 0);
    }
    (a as usize, b as usize)
}

/// Indices of sorted `angles` within `[lo, hi]`, one index of margin; half-open.
fn angle_range(angles: &[f64], lo: f64, hi: f64) -> (usize, usize) {
    let a = angles.partition_point(|&x| x < lo).saturating_sub(1);
    let b = (angles.partition_point(|&x| x <= hi) + 1).min(angles.len());
    if a >= b {
        (0, 0)
    } else {
        (a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pinhole_directions_follow_opencv() {
        let cam = Camera::pinhole(100.0, 100.0, 2.0, 1.0, 5, 3, 1, 0.1, 10.0).unwrap();
        assert_eq!((cam.rows(), cam.cols()), (3, 5));
        // Principal point looks straight ahead; u > cx is +x (right), v > cy is +y (down).
        let d = cam.directions()[cam.cols() + 2];
        assert_eq!(d, [0.0, 0.0, 1.0]);
        let d = cam.directions()[2 * cam.cols() + 4];
        assert!(d[0] > 0.0 && d[1] > 0.0 && d[2] > 0.0);
        let (t0, t1) = cam.t_range(0);
        assert!((t0 * cam.directions()[0][2] - 0.1).abs() < 1e-15);
        assert!((t1 * cam.directions()[0][2] - 10.0).abs() < 1e-12);
    }

    #[test]
    fn stride_rounds_up() {
        let cam = Camera::pinhole(1.0, 1.0, 0.0, 0.0, 320, 240, 3, 0.1, 10.0).unwrap();
        assert_eq!((cam.rows(), cam.cols()), (80, 107));
    }

    #[test]
    fn bad_arguments_name_themselves() {
        let e = Camera::pinhole(0.0, 1.0, 0.0, 0.0, 3, 3, 1, 0.1, 1.0).unwrap_err();
        assert!(e.to_string().contains("`fx`"));
        let e = Camera::pinhole(1.0, 1.0, 0.0, 0.0, 3, 3, 0, 0.1, 1.0).unwrap_err();
        assert!(e.to_string().contains("`stride`"));
        let e = Camera::pinhole(1.0, 1.0, 0.0, 0.0, 3, 3, 1, 1.0, 0.5).unwrap_err();
        assert!(e.to_string().contains("`far`"));
        let e = Camera::angular(vec![0.1, 0.0], vec![0.0], 0.1, 1.0).unwrap_err();
        assert!(e.to_string().contains("`horizontal_angles`"));
    }

    #[test]
    fn footprint_of_box_far_away_is_small_and_behind_is_none() {
        let cam = Camera::pinhole(300.0, 300.0, 160.0, 120.0, 320, 240, 1, 0.1, 10.0).unwrap();
        let b = crate::Aabb {
            min: [-0.05, -0.05, 0.95],
            max: [0.05, 0.05, 1.05],
        };
        let fp = cam.footprint(&b.corners()).unwrap();
        assert!(fp.c0 >= 140 && fp.c1 <= 180 && fp.r0 >= 100 && fp.r1 <= 140);
        let b = crate::Aabb {
            min: [-0.05, -0.05, -2.0],
            max: [0.05, 0.05, -1.0],
        };
        assert!(cam.footprint(&b.corners()).is_none());
    }
}
