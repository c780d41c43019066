//! Prior mean functions of the GPIS.
//!
//! The paper uses a zero mean. The original implementation has a variant with an ellipsoid prior
//! mean (Martens et al. 2017 use a sphere). Here the ellipsoid mean is the approximate signed
//! distance `m(x) = s (|q| - 1)`, `q = diag(1/a) R^T (x - c)`, `s = mean(a)`: negative inside,
//! positive outside, and exactly `|x - c| - r` for a sphere of radius `r`.

use crate::error::{GpisError, Result};

/// A prior mean function `m(x)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PriorMean {
    /// `m(x) = 0` (the paper's choice).
    Zero,
    /// Approximate signed distance to an ellipsoid.
    Ellipsoid {
        /// Centre `c` (metres).
        centre: [f64; 3],
        /// Rotation `R` whose columns are the ellipsoid's axes in the data frame, row-major.
        rotation: [[f64; 3]; 3],
        /// Semi-axis lengths `a` (metres, > 0).
        semi_axes: [f64; 3],
    },
}

impl PriorMean {
    /// A sphere prior `m(x) = |x - c| - r`.
    pub fn sphere(centre: [f64; 3], radius: f64) -> Result<Self> {
        Self::ellipsoid(
            centre,
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            [radius; 3],
        )
    }

    /// An ellipsoid prior; validates finiteness and positive semi-axes.
    pub fn ellipsoid(
        centre: [f64; 3],
        rotation: [[f64; 3]; 3],
        semi_axes: [f64; 3],
    ) -> Result<Self> {
        if !centre.iter().all(|v| v.is_finite()) {
            return Err(GpisError::InvalidArgument {
                name: "prior_centre",
                reason: "must be finite".into(),
            });
        }
        if !rotation.iter().flatten().all(|v| v.is_finite()) {
            return Err(GpisError::InvalidArgument {
                name: "prior_rotation",
                reason: "must be finite".into(),
            });
        }
        if !semi_axes.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(GpisError::InvalidArgument {
                name: "prior_semi_axes",
                reason: format!("must be finite and > 0, got {semi_axes:?}"),
            });
        }
        Ok(Self::Ellipsoid {
            centre,
            rotation,
            semi_axes,
        })
    }

    /// `m(x)`.
    #[inline]
    pub fn value(&self, x: &[f64; 3]) -> f64 {
        match self {
            PriorMean::Zero => 0.0,
            PriorMean::Ellipsoid { .. } => {
                let (q, s) = self.local(x);
                s * (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() - s
            }
        }
    }

    /// `dm/dx`.
    #[inline]
    pub fn gradient(&self, x: &[f64; 3]) -> [f64; 3] {
        match self {
            PriorMean::Zero => [0.0; 3],
            PriorMean::Ellipsoid {
                rotation,
                semi_axes,
                ..
            } => {
                let (q, s) = self.local(x);
                let nq = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
                if nq == 0.0 {
                    return [0.0; 3];
                }
                // d|q|/dx = R diag(1/a) q / |q|
                let w = [
                    q[0] / (semi_axes[0] * nq),
                    q[1] / (semi_axes[1] * nq),
                    q[2] / (semi_axes[2] * nq),
                ];
                let mut g = [0.0; 3];
                for (r, gr) in g.iter_mut().enumerate() {
                    *gr =
                        s * (rotation[r][0] * w[0] + rotation[r][1] * w[1] + rotation[r][2] * w[2]);
                }
                g
            }
        }
    }

    fn local(&self, x: &[f64; 3]) -> ([f64; 3], f64) {
        match self {
            PriorMean::Zero => ([0.0; 3], 0.0),
            PriorMean::Ellipsoid {
                centre,
                rotation,
                semi_axes,
            } => {
                let d = [x[0] - centre[0], x[1] - centre[1], x[2] - centre[2]];
                let mut q = [0.0; 3];
                for (c, qc) in q.iter_mut().enumerate() {
                    // (R^T d)_c = sum_r R[r][c] d[r]
                    *qc = (rotation[0][c] * d[0] + rotation[1][c] * d[1] + rotation[2][c] * d[2])
                        / semi_axes[c];
                }
                let s = (semi_axes[0] + semi_axes[1] + semi_axes[2]) / 3.0;
                (q, s)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_prior_is_signed_distance() {
        let p = PriorMean::sphere([0.1, 0.2, 0.3], 0.05).unwrap();
        assert!((p.value(&[0.1, 0.2, 0.3]) + 0.05).abs() < 1e-15);
        assert!((p.value(&[0.2, 0.2, 0.3]) - 0.05).abs() < 1e-15);
        let g = p.gradient(&[0.1, 0.2, 0.5]);
        assert!((g[2] - 1.0).abs() < 1e-12 && g[0].abs() < 1e-12);
    }

    #[test]
    fn ellipsoid_gradient_matches_finite_differences() {
        let (c, s) = (0.6f64.cos(), 0.6f64.sin());
        let rot = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let p = PriorMean::ellipsoid([0.0, 0.1, 0.0], rot, [0.1, 0.05, 0.03]).unwrap();
        let x = [0.03, 0.12, -0.02];
        let g = p.gradient(&x);
        let h = 1e-7;
        for d in 0..3 {
            let mut xp = x;
            let mut xm = x;
            xp[d] += h;
            xm[d] -= h;
            let fd = (p.value(&xp) - p.value(&xm)) / (2.0 * h);
            assert!((fd - g[d]).abs() < 1e-7);
        }
        assert!(PriorMean::ellipsoid([0.0; 3], rot, [0.1, 0.0, 0.1]).is_err());
    }
}
