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
            KernelKind::SquaredExponential => self.variance * fast_exp(-0.5 * r2 / (l * l)),
            KernelKind::Matern52 => {
                let s = SQRT5 * r2.sqrt() / l;
                self.variance * (1.0 + s + s * s / 3.0) * fast_exp(-s)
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
                -self.variance * 5.0 / (3.0 * l * l) * (1.0 + s) * fast_exp(-s)
            }
            KernelKind::ThinPlate => {
                // d/dr [v (2 r^3/R^3 - 3 r^2/R^2 + 1)] / r = v (6 r / R^3 - 6 / R^2)
                let r = r2.sqrt();
                self.variance * (6.0 * r / (l * l * l) - 6.0 / (l * l))
            }
        }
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
                self.variance * s * s / 3.0 * (1.0 + s) * fast_exp(-s)
            }
            KernelKind::ThinPlate => {
                let u = r2.sqrt() / l;
                6.0 * self.variance * u * u * (1.0 - u)
            }
        };
        [dl, k]
    }

    /// Turn squared distances into kernel values in place (`v[i] <- k(r2 = v[i])`). The SE case
    /// runs a vectorised exponential (AVX2+FMA when the CPU has it).
    #[inline]
    pub fn values_from_r2_in_place(&self, v: &mut [f64]) {
        match self.kind {
            KernelKind::SquaredExponential => {
                let c = -0.5 / (self.length_scale * self.length_scale);
                scaled_exp_in_place(v, c, self.variance);
            }
            _ => v.iter_mut().for_each(|r2| *r2 = self.eval_r2(*r2)),
        }
    }

    /// `out[p] = k(q, x[p])` for all `p`.
    #[inline]
    pub fn column(&self, x: &[[f64; 3]], q: &[f64; 3], out: &mut [f64]) {
        for (o, xp) in out.iter_mut().zip(x) {
            *o = dist2(q, xp);
        }
        self.values_from_r2_in_place(out);
    }

    /// `k(x, x)`, the prior variance of the latent function.
    #[inline(always)]
    pub fn diag(&self) -> f64 {
        self.variance
    }
}

/// `exp(x)` without a libm call: Cody-Waite reduction `x = k ln 2 + r`, `|r| <= ln 2 / 2`, a
/// degree-13 Taylor polynomial in `r` (truncation error below 1e-17 relative) and `2^k` from
/// the exponent bits. Branch-free, so loops over it vectorise; about 2 ulp. Returns 0 below
/// -708 (where `exp` is subnormal) and saturates above 709.
#[inline(always)]
pub fn fast_exp(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    // ln 2 split into a head with trailing zero bits (k * LN2_HI is exact) and a tail (fdlibm).
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 * 2^52: adding it rounds to an integer
                                                // max/min rather than clamp: same result for non-NaN input, and it vectorises
    #[allow(clippy::manual_clamp)]
    let xc = x.max(-708.0).min(709.0);
    let t = xc * LOG2E + MAGIC;
    let k = t - MAGIC;
    let ki = (t.to_bits() as i64).wrapping_sub(MAGIC.to_bits() as i64);
    let r = (xc - k * LN2_HI) - k * LN2_LO;
    // Horner with 1/j! coefficients, j = 0..13
    let mut p = 1.0 / 6_227_020_800.0;
    p = p * r + 1.0 / 479_001_600.0;
    p = p * r + 1.0 / 39_916_800.0;
    p = p * r + 1.0 / 3_628_800.0;
    p = p * r + 1.0 / 362_880.0;
    p = p * r + 1.0 / 40_320.0;
    p = p * r + 1.0 / 5_040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    let scale = f64::from_bits(((ki + 1023) as u64) << 52);
    if x < -708.0 {
        0.0
    } else {
        p * scale
    }
}

/// In place `v[i] <- scale * exp(c * v[i])`, dispatching at run time to an AVX2+FMA build of the
/// same branch-free code (identical results: no operation is fused).
pub fn scaled_exp_in_place(v: &mut [f64], c: f64, scale: f64) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, the only feature the function is compiled for.
            unsafe { scaled_exp_avx2(v, c, scale) };
            return;
        }
    }
    scaled_exp_generic(v, c, scale);
}

#[inline(always)]
fn scaled_exp_generic(v: &mut [f64], c: f64, scale: f64) {
    for x in v.iter_mut() {
        *x = scale * fast_exp(c * *x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn scaled_exp_avx2(v: &mut [f64], c: f64, scale: f64) {
    scaled_exp_generic(v, c, scale);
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
            // d k / d x = grad_factor_r2(|x - y|^2) (x - y), as `Gp::mean_gradient` uses it.
            let f = k.grad_factor_r2(dist2(&x, &y));
            let g = [0, 1, 2].map(|d| f * (x[d] - y[d]));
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
    fn fast_exp_matches_std_exp() {
        let mut worst: f64 = 0.0;
        for i in 0..=200_000 {
            let x = -708.0 + 1417.0 * i as f64 / 200_000.0;
            let (a, b) = (fast_exp(x), x.exp());
            worst = worst.max((a - b).abs() / b);
        }
        for x in [0.0, -1e-300, 1e-12, -0.5 * f64::EPSILON, -0.3466, 0.3466] {
            worst = worst.max((fast_exp(x) - x.exp()).abs() / x.exp());
        }
        assert!(worst < 1e-15, "max relative error {worst:e}");
        assert_eq!(fast_exp(-800.0), 0.0);
        let mut v: Vec<f64> = (0..1000).map(|i| i as f64 * 0.37).collect();
        let want: Vec<f64> = v.iter().map(|r| 1.7 * fast_exp(-0.2 * r)).collect();
        scaled_exp_in_place(&mut v, -0.2, 1.7);
        assert_eq!(v, want);
        assert_eq!(fast_exp(0.0), 1.0);
    }

    #[test]
    fn rejects_non_positive_hyperparameters() {
        assert!(Kernel::se(0.0, 1.0).is_err());
        assert!(Kernel::se(0.1, -1.0).is_err());
        assert!(Kernel::se(f64::NAN, 1.0).is_err());
        assert!(Kernel::se(0.1, 2.0).is_ok());
    }
}
