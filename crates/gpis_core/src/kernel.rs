//! Stationary covariance kernels on R^3 with their gradients.
//!
//! Every kernel is a function of the distance `r = |x - y|` only. Each provides
//! - the value `k(r)`,
//! - the gradient in the first argument, `dk/dx = g(r) (x - y)` (used for surface normals),
//! - the gradients in the log-hyperparameters `(log length_scale, log variance)` (used to
//!   maximise the log marginal likelihood).

use crate::error::{GpisError, Result};

/// Which covariance function.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelKind {
    /// Squared exponential `variance * exp(-r^2 / (2 l^2))` (the paper's kernel).
    SquaredExponential,
    /// Matern 5/2: `variance * (1 + s + s^2/3) exp(-s)`, `s = sqrt(5) r / l`.
    Matern52,
    /// Thin-plate kernel of Williams & Fitzgibbon (2006), normalised so that `k(0) = variance`:
    /// `variance * (2 r^3 - 3 R r^2 + R^3) / R^3` with `R = length_scale`. It is positive
    /// definite only while `R` is at least the largest distance between points (their choice:
    /// `R` = the data's diameter).
    ThinPlate,
}

/// A kernel with its hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kernel {
    /// The covariance function.
    pub kind: KernelKind,
    /// Length scale `l` (metres); for the thin-plate kernel, the radius `R`.
    pub length_scale: f64,
    /// Signal variance (value at `r = 0`).
    pub variance: f64,
}

const SQRT5: f64 = 2.236_067_977_499_79;

impl Kernel {
    /// Build a kernel, validating the hyperparameters (finite and positive).
    pub fn new(kind: KernelKind, length_scale: f64, variance: f64) -> Result<Self> {
        if !(length_scale.is_finite() && length_scale > 0.0) {
            return Err(GpisError::InvalidArgument {
                name: "length_scale",
                reason: format!("must be finite and > 0, got {length_scale}"),
            });
        }
        if !(variance.is_finite() && variance > 0.0) {
            return Err(GpisError::InvalidArgument {
                name: "variance",
                reason: format!("must be finite and > 0, got {variance}"),
            });
        }
        Ok(Self {
            kind,
            length_scale,
            variance,
        })
    }

    /// Squared exponential kernel.
    pub fn se(length_scale: f64, variance: f64) -> Result<Self> {
        Self::new(KernelKind::SquaredExponential, length_scale, variance)
    }

    /// `k(x, y)` from the squared distance `r2 = |x - y|^2`.
    #[inline(always)]
    pub fn eval_r2(&self, r2: f64) -> f64 {
        let l = self.length_scale;
        match self.kind {
            KernelKind::SquaredExponential => self.variance * (-0.5 * r2 / (l * l)).exp(),
            KernelKind::Matern52 => {
                let s = SQRT5 * r2.sqrt() / l;
                self.variance * (1.0 + s + s * s / 3.0) * (-s).exp()
            }
            KernelKind::ThinPlate => {
                let r = r2.sqrt();
                let u = r / l;
                self.variance * (2.0 * u * u * u - 3.0 * u * u + 1.0)
            }
        }
    }

    /// `k(x, y)`.
    #[inline(always)]
    pub fn eval(&self, x: &[f64; 3], y: &[f64; 3]) -> f64 {
        self.eval_r2(dist2(x, y))
    }

    /// Scalar `g(r)` with `dk/dx = g(r) (x - y)`, from the squared distance.
    #[inline(always)]
    pub fn grad_factor_r2(&self, r2: f64) -> f64 {
        let l = self.length_scale;
        match self.kind {
            KernelKind::SquaredExponential => -self.eval_r2(r2) / (l * l),
            KernelKind::Matern52 => {
                let s = SQRT5 * r2.sqrt() / l;
                -self.variance * 5.0 / (3.0 * l * l) * (1.0 + s) * (-s).exp()
            }
            KernelKind::ThinPlate => {
                // d/dr [v (2 r^3/R^3 - 3 r^2/R^2 + 1)] / r = v (6 r / R^3 - 6 / R^2)
                let r = r2.sqrt();
                self.variance * (6.0 * r / (l * l * l) - 6.0 / (l * l))
            }
        }
    }

    /// Gradient of `k(x, y)` with respect to `x`.
    #[inline(always)]
    pub fn grad_x(&self, x: &[f64; 3], y: &[f64; 3]) -> [f64; 3] {
        let d = [x[0] - y[0], x[1] - y[1], x[2] - y[2]];
        let g = self.grad_factor_r2(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        [g * d[0], g * d[1], g * d[2]]
    }

    /// Derivatives of `k` with respect to `(log length_scale, log variance)`.
    #[inline(always)]
    pub fn grad_log_hyper_r2(&self, r2: f64) -> [f64; 2] {
        let l = self.length_scale;
        let k = self.eval_r2(r2);
        let dl = match self.kind {
            KernelKind::SquaredExponential => k * r2 / (l * l),
            KernelKind::Matern52 => {
                let s = SQRT5 * r2.sqrt() / l;
                self.variance * s * s / 3.0 * (1.0 + s) * (-s).exp()
            }
            KernelKind::ThinPlate => {
                let u = r2.sqrt() / l;
                6.0 * self.variance * u * u * (1.0 - u)
            }
        };
        [dl, k]
    }

    /// `k(x, x)`, the prior variance of the latent function.
    #[inline(always)]
    pub fn diag(&self) -> f64 {
        self.variance
    }
}

/// Squared Euclidean distance.
#[inline(always)]
pub fn dist2(x: &[f64; 3], y: &[f64; 3]) -> f64 {
    let a = x[0] - y[0];
    let b = x[1] - y[1];
    let c = x[2] - y[2];
    a * a + b * b + c * c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kernels() -> Vec<Kernel> {
        vec![
            Kernel::new(KernelKind::SquaredExponential, 0.13, 1.7).unwrap(),
            Kernel::new(KernelKind::Matern52, 0.13, 1.7).unwrap(),
            Kernel::new(KernelKind::ThinPlate, 0.9, 1.7).unwrap(),
        ]
    }

    #[test]
    fn gradient_in_x_matches_finite_differences() {
        let x = [0.1, -0.05, 0.2];
        let y = [0.03, 0.02, 0.11];
        let h = 1e-6;
        for k in kernels() {
            let g = k.grad_x(&x, &y);
            for d in 0..3 {
                let mut xp = x;
                let mut xm = x;
                xp[d] += h;
                xm[d] -= h;
                let fd = (k.eval(&xp, &y) - k.eval(&xm, &y)) / (2.0 * h);
                assert!(
                    (fd - g[d]).abs() < 1e-7,
                    "{:?} d={d}: {fd} vs {}",
                    k.kind,
                    g[d]
                );
            }
        }
    }

    #[test]
    fn gradient_in_log_hyperparameters_matches_finite_differences() {
        let r2 = 0.031;
        let h: f64 = 1e-6;
        for k in kernels() {
            let g = k.grad_log_hyper_r2(r2);
            let mut kp = k;
            let mut km = k;
            kp.length_scale *= h.exp();
            km.length_scale *= (-h).exp();
            let fd = (kp.eval_r2(r2) - km.eval_r2(r2)) / (2.0 * h);
            assert!((fd - g[0]).abs() < 1e-7, "{:?}: {fd} vs {}", k.kind, g[0]);
            let mut kp = k;
            let mut km = k;
            kp.variance *= h.exp();
            km.variance *= (-h).exp();
            let fd = (kp.eval_r2(r2) - km.eval_r2(r2)) / (2.0 * h);
            assert!((fd - g[1]).abs() < 1e-7);
        }
    }

    #[test]
    fn rejects_non_positive_hyperparameters() {
        assert!(Kernel::se(0.0, 1.0).is_err());
        assert!(Kernel::se(0.1, -1.0).is_err());
        assert!(Kernel::se(f64::NAN, 1.0).is_err());
        assert!(Kernel::se(0.1, 2.0).is_ok());
    }
}
