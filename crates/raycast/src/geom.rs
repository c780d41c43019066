//! Small vector helpers and affine transforms (`[f64; 3]` is the crate's one point type).

use crate::error::{RaycastError, Result};

/// A point or vector in 3-D, metres.
pub type Vec3 = [f64; 3];

#[inline(always)]
pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
pub(crate) fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
pub(crate) fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline(always)]
pub(crate) fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub(crate) fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
pub(crate) fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

#[inline(always)]
pub(crate) fn is_finite3(a: Vec3) -> bool {
    a[0].is_finite() && a[1].is_finite() && a[2].is_finite()
}

/// Axis-aligned bounding box in f64.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Lower corner.
    pub min: Vec3,
    /// Upper corner.
    pub max: Vec3,
}

impl Aabb {
    /// The empty box (grows from nothing).
    pub fn empty() -> Self {
        Aabb {
            min: [f64::INFINITY; 3],
            max: [f64::NEG_INFINITY; 3],
        }
    }

    /// Grow to contain `p`.
    #[inline]
    pub fn grow(&mut self, p: Vec3) {
        for k in 0..3 {
            self.min[k] = self.min[k].min(p[k]);
            self.max[k] = self.max[k].max(p[k]);
        }
    }

    /// Grow to contain `b`.
    #[inline]
    pub fn merge(&mut self, b: &Aabb) {
        for k in 0..3 {
            self.min[k] = self.min[k].min(b.min[k]);
            self.max[k] = self.max[k].max(b.max[k]);
        }
    }

    /// Half the surface area (the SAH only needs ratios); 0 for an empty box.
    #[inline]
    pub fn half_area(&self) -> f64 {
        let e = sub(self.max, self.min);
        if e[0] < 0.0 || e[1] < 0.0 || e[2] < 0.0 {
            return 0.0;
        }
        e[0] * e[1] + e[1] * e[2] + e[2] * e[0]
    }

    /// The eight corners, bit k of the index selects max along axis k.
    pub fn corners(&self) -> [Vec3; 8] {
        let mut c = [[0.0; 3]; 8];
        for (i, ci) in c.iter_mut().enumerate() {
            for k in 0..3 {
                ci[k] = if (i >> k) & 1 == 1 {
                    self.max[k]
                } else {
                    self.min[k]
                };
            }
        }
        c
    }
}

/// An affine map `b_from_a` stored as the top three rows of a 4x4 matrix (row-major).
///
/// Poses are normally rigid; any invertible affine map is accepted because ray parameters are
/// invariant under affine maps when the direction is mapped without renormalisation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Affine {
    /// Rows of the 3x4 matrix `[R | p]`.
    pub m: [[f64; 4]; 3],
}

impl Affine {
    /// The identity map.
    pub fn identity() -> Self {
        Affine {
            m: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ],
        }
    }

    /// Build from a row-major 4x4 matrix, checking that it is finite, has bottom row
    /// `[0, 0, 0, 1]` and an invertible 3x3 block. `name` is used in the error message.
    pub fn from_matrix4(a: &[f64; 16], name: &'static str) -> Result<Self> {
        if a.iter().any(|x| !x.is_finite()) {
            return Err(RaycastError::invalid(name, "pose contains NaN or inf"));
        }
        let bottom = [a[12], a[13], a[14], a[15]];
        let ok = bottom[0].abs() < 1e-9
            && bottom[1].abs() < 1e-9
            && bottom[2].abs() < 1e-9
            && (bottom[3] - 1.0).abs() < 1e-9;
        if !ok {
            return Err(RaycastError::invalid(
                name,
                format!("bottom row of a pose must be [0, 0, 0, 1], got {bottom:?}"),
            ));
        }
        let t = Affine {
            m: [
                [a[0], a[1], a[2], a[3]],
                [a[4], a[5], a[6], a[7]],
                [a[8], a[9], a[10], a[11]],
            ],
        };
        let det = t.det3();
        let sc = (0..3)
            .map(|r| norm([t.m[r][0], t.m[r][1], t.m[r][2]]))
            .product::<f64>();
        if !(det.abs() > 1e-12 * sc) || sc == 0.0 {
            return Err(RaycastError::invalid(
                name,
                "pose rotation block is singular",
            ));
        }
        Ok(t)
    }

    fn det3(&self) -> f64 {
        let m = &self.m;
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    }

    /// Map a point.
    #[inline(always)]
    pub fn point(&self, p: Vec3) -> Vec3 {
        let m = &self.m;
        [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + m[0][3],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + m[1][3],
            m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3],
        ]
    }

    /// Map a direction (no translation).
    #[inline(always)]
    pub fn vector(&self, v: Vec3) -> Vec3 {
        let m = &self.m;
        [
            m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
            m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
        ]
    }

    /// The translation column.
    pub fn translation(&self) -> Vec3 {
        [self.m[0][3], self.m[1][3], self.m[2][3]]
    }

    /// The inverse map (`a_from_b` for a `b_from_a`).
    pub fn inverse(&self) -> Affine {
        let m = &self.m;
        let det = self.det3();
        let inv_det = 1.0 / det;
        let mut r = [[0.0; 3]; 3];
        r[0][0] = (m[1][1] * m[2][2] - m[1][2] * m[2][1]) * inv_det;
        r[0][1] = (m[0][2] * m[2][1] - m[0][1] * m[2][2]) * inv_det;
        r[0][2] = (m[0][1] * m[1][2] - m[0][2] * m[1][1]) * inv_det;
        r[1][0] = (m[1][2] * m[2][0] - m[1][0] * m[2][2]) * inv_det;
        r[1][1] = (m[0][0] * m[2][2] - m[0][2] * m[2][0]) * inv_det;
        r[1][2] = (m[0][2] * m[1][0] - m[0][0] * m[1][2]) * inv_det;
        r[2][0] = (m[1][0] * m[2][1] - m[1][1] * m[2][0]) * inv_det;
        r[2][1] = (m[0][1] * m[2][0] - m[0][0] * m[2][1]) * inv_det;
        r[2][2] = (m[0][0] * m[1][1] - m[0][1] * m[1][0]) * inv_det;
        let p = self.translation();
        let mut out = [[0.0; 4]; 3];
        for i in 0..3 {
            out[i][..3].copy_from_slice(&r[i]);
            out[i][3] = -(r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]);
        }
        Affine { m: out }
    }
}
