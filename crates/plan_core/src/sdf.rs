//! Exact signed distances (negative inside) and their gradients: the camera's viewable region
//! (a truncated circular cone) and the table (an axis-aligned box), as in `recon.sim.geometry`.

use crate::{add, check, m3, mv, sub, Result, M3, V3};

/// Truncated cone with apex at the camera centre: camera-frame points `(r, z)` (`r` = distance
/// from the optical axis) are inside when `near <= z <= far` and `r <= z tan(half_angle)`.
#[derive(Clone, Debug)]
pub struct ViewCone {
    cw_r: M3,
    cw_t: V3,
    wc_r: M3,
    tan: f64,
    near: f64,
    far: f64,
}

impl ViewCone {
    /// `world_from_camera (4, 4)` row-major, its inverse `camera_from_world`, `half_angle` in
    /// (0, pi/2), `0 <= near < far`.
    pub fn new(
        world_from_camera: &[f64],
        camera_from_world: &[f64],
        half_angle: f64,
        near: f64,
        far: f64,
    ) -> Result<Self> {
        check(world_from_camera, 16, "world_from_camera")?;
        check(camera_from_world, 16, "camera_from_world")?;
        if !(half_angle > 0.0 && half_angle < std::f64::consts::FRAC_PI_2) {
            return Err(crate::PlanError::invalid(
                "half_angle",
                "must be in (0, pi/2)",
            ));
        }
        if !(near >= 0.0 && far > near && far.is_finite()) {
            return Err(crate::PlanError::invalid("near", "need 0 <= near < far"));
        }
        let rot = |p: &[f64]| m3(&[p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]]);
        let c = camera_from_world;
        Ok(ViewCone {
            cw_r: rot(camera_from_world),
            cw_t: [c[3], c[7], c[11]],
            wc_r: rot(world_from_camera),
            tan: half_angle.tan(),
            near,
            far,
        })
    }

    /// Signed distance of world point `p` and its gradient (world frame).
    pub fn eval(&self, p: V3) -> (f64, V3) {
        let local = add(mv(&self.cw_r, p), self.cw_t);
        let r = (local[0] * local[0] + local[1] * local[1]).sqrt();
        let q = [r, local[2]];
        let t = self.tan;
        let verts = [
            [0.0, self.near],
            [self.near * t, self.near],
            [self.far * t, self.far],
            [0.0, self.far],
        ];
        let (mut best_d, mut best_c) = (f64::INFINITY, [0.0; 2]);
        for s in 0..3 {
            let (a, b) = (verts[s], verts[s + 1]);
            let ab = [b[0] - a[0], b[1] - a[1]];
            let u =
                ((q[0] - a[0]) * ab[0] + (q[1] - a[1]) * ab[1]) / (ab[0] * ab[0] + ab[1] * ab[1]);
            let u = u.clamp(0.0, 1.0);
            let c = [a[0] + u * ab[0], a[1] + u * ab[1]];
            let d = ((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2)).sqrt();
            if d < best_d {
                best_d = d;
                best_c = c;
            }
        }
        let inside = q[1] >= self.near && q[1] <= self.far && q[0] <= q[1] * t;
        let diff = [q[0] - best_c[0], q[1] - best_c[1]];
        let nd = (diff[0] * diff[0] + diff[1] * diff[1]).sqrt();
        let mut g2 = if nd > 1e-12 {
            [diff[0] / nd, diff[1] / nd]
        } else if (q[1] - self.near).abs() < 1e-9 {
            [0.0, -1.0]
        } else if (q[1] - self.far).abs() < 1e-9 {
            [0.0, 1.0]
        } else {
            let h = (1.0 + t * t).sqrt();
            [1.0 / h, -t / h]
        };
        if inside {
            g2 = [-g2[0], -g2[1]];
        }
        let radial = if r > 1e-12 {
            [local[0] / r, local[1] / r, 0.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let gl = [
            g2[0] * radial[0],
            g2[0] * radial[1],
            g2[0] * radial[2] + g2[1],
        ];
        let sd = if inside { -best_d } else { best_d };
        (sd, mv(&self.wc_r, gl))
    }
}

/// Axis-aligned box (world frame).
#[derive(Clone, Debug)]
pub struct TableBox {
    centre: V3,
    half: V3,
}

impl TableBox {
    /// `centre (3)`, `half_extents (3)` positive.
    pub fn new(centre: &[f64], half_extents: &[f64]) -> Result<Self> {
        check(centre, 3, "centre")?;
        check(half_extents, 3, "half_extents")?;
        if half_extents.iter().any(|&h| h.is_nan() || h <= 0.0) {
            return Err(crate::PlanError::invalid(
                "half_extents",
                "must be positive",
            ));
        }
        Ok(TableBox {
            centre: crate::v3(centre),
            half: crate::v3(half_extents),
        })
    }

    /// Signed distance of `p` and its gradient (unit except on the medial axis).
    pub fn eval(&self, p: V3) -> (f64, V3) {
        let rel = sub(p, self.centre);
        let d = [
            rel[0].abs() - self.half[0],
            rel[1].abs() - self.half[1],
            rel[2].abs() - self.half[2],
        ];
        let out = [d[0].max(0.0), d[1].max(0.0), d[2].max(0.0)];
        let norm = (out[0] * out[0] + out[1] * out[1] + out[2] * out[2]).sqrt();
        let dmax = d[0].max(d[1]).max(d[2]);
        let sd = norm + dmax.min(0.0);
        let sign = |k: usize| if rel[k] >= 0.0 { 1.0 } else { -1.0 };
        let mut g = [0.0; 3];
        if norm > 0.0 {
            for k in 0..3 {
                g[k] = sign(k) * out[k] / norm;
            }
        } else {
            // first index of the largest component, as numpy's argmax
            let k = if d[0] >= d[1] && d[0] >= d[2] {
                0
            } else if d[1] >= d[2] {
                1
            } else {
                2
            };
            g[k] = sign(k);
        }
        (sd, g)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EYE: [f64; 16] = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];

    #[test]
    fn cone_distances_on_the_axis_and_the_slant() {
        let c = ViewCone::new(&EYE, &EYE, std::f64::consts::FRAC_PI_4, 0.1, 3.0).unwrap();
        // on the axis at z = 1: nearest boundary is the slant at distance 1 / sqrt(2); moving
        // off the axis (+x) or towards the near cap (-z) approaches it
        let (sd, g) = c.eval([0.0, 0.0, 1.0]);
        let h = 0.5f64.sqrt();
        assert!((sd + h).abs() < 1e-12, "{sd}");
        assert!((g[0] - h).abs() < 1e-12 && g[1].abs() < 1e-12 && (g[2] + h).abs() < 1e-12);
        // beyond far on the axis: distance to the far cap, gradient +z
        let (sd, g) = c.eval([0.0, 0.0, 3.5]);
        assert!((sd - 0.5).abs() < 1e-12 && (g[2] - 1.0).abs() < 1e-12);
        // outside the slant at z = 1, r = 2: distance (2 - 1) / sqrt(2)
        let (sd, _) = c.eval([0.0, 2.0, 1.0]);
        assert!((sd - 0.5f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn box_distances_inside_and_outside() {
        let b = TableBox::new(&[0.0, 0.0, 0.0], &[1.0, 2.0, 0.5]).unwrap();
        let (sd, g) = b.eval([0.2, 0.0, 0.1]);
        assert!((sd + 0.4).abs() < 1e-12 && g == [0.0, 0.0, 1.0]);
        let (sd, g) = b.eval([2.0, 3.0, 0.0]);
        assert!((sd - 2f64.sqrt()).abs() < 1e-12);
        assert!((g[0] - 0.5f64.sqrt()).abs() < 1e-12 && (g[1] - 0.5f64.sqrt()).abs() < 1e-12);
        assert!(TableBox::new(&[0.0; 3], &[1.0, 0.0, 1.0]).is_err());
    }
}
