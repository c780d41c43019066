//! The entropy fast path for the planner (Eq. 17-18).
//!
//! One plan scores many subsets `S_c` of one candidate set `S_e` (the estimated surface's
//! vertices). The posterior covariance of a subset given the training set is the principal
//! submatrix of the posterior covariance of `S_e`:
//! `Sigma_{S_c|S_t} = [K_ee + noise I - K_et K_y^{-1} K_te]_{S_c, S_c}`. So [`EntropyContext`]
//! computes that m x m matrix once, and each entropy is a gather plus a k x k Cholesky
//! log-determinant.

use faer::{Mat, Par};
use rayon::prelude::*;

use crate::error::{GpisError, Result};
use crate::gp::{Gp, LN_2PI_E};
use crate::linalg::{cholesky_jitter, logdet_from_chol, par_big};

/// Precomputed posterior covariance (noise on the diagonal) of a candidate set `S_e`.
#[derive(Debug, Clone)]
pub struct EntropyContext {
    cov: Mat<f64>,
}

impl EntropyContext {
    /// Precompute for the candidate points `points_e` (m x 3).
    pub fn new(gp: &Gp, points_e: &[[f64; 3]]) -> Result<Self> {
        if points_e.is_empty() {
            return Err(GpisError::InvalidArgument {
                name: "points_e",
                reason: "need at least one candidate point".into(),
            });
        }
        crate::gp::check_points("points_e", points_e)?;
        let cov = gp.posterior_covariance(points_e, true, par_big())?;
        Ok(Self { cov })
    }

    /// Number of candidate points `m`.
    pub fn len(&self) -> usize {
        self.cov.nrows()
    }

    /// Whether there are no candidate points (never true for a constructed context).
    pub fn is_empty(&self) -> bool {
        self.cov.nrows() == 0
    }

    /// The full m x m posterior covariance (noise on the diagonal).
    pub fn covariance(&self) -> &Mat<f64> {
        &self.cov
    }

    /// Sorted unique indices, validated against `m`.
    fn normalise(&self, idx: &[i64]) -> Result<Vec<usize>> {
        let m = self.len() as i64;
        let mut v = Vec::with_capacity(idx.len());
        for &i in idx {
            if i < 0 || i >= m {
                return Err(GpisError::InvalidArgument {
                    name: "indices",
                    reason: format!("index {i} out of range for {m} candidate points"),
                });
            }
            v.push(i as usize);
        }
        v.sort_unstable();
        v.dedup();
        Ok(v)
    }

    /// `H(S_c | S_t)` in nats for `S_c = points_e[indices]`; duplicate indices count once (a set);
    /// an empty set has entropy 0.
    pub fn entropy(&self, indices: &[i64]) -> Result<f64> {
        let idx = self.normalise(indices)?;
        self.entropy_sorted(&idx, Par::Seq)
    }

    fn entropy_sorted(&self, idx: &[usize], par: Par) -> Result<f64> {
        let k = idx.len();
        if k == 0 {
            return Ok(0.0);
        }
        let mut sub = Mat::<f64>::zeros(k, k);
        for (b, &jb) in idx.iter().enumerate() {
            let src = self.cov.col(jb);
            // only the lower triangle is read by the factorisation
            for (a, &ia) in idx.iter().enumerate().skip(b) {
                sub[(a, b)] = src[ia];
            }
        }
        let (l, _) = cholesky_jitter(sub.as_ref(), par)?;
        Ok(0.5 * (k as f64 * LN_2PI_E + logdet_from_chol(l.as_ref())))
    }

    /// Entropies of many subsets, in parallel over subsets (rayon; each factorisation is
    /// sequential so the threads do not oversubscribe).
    pub fn entropy_many(&self, subsets: &[Vec<i64>]) -> Result<Vec<f64>> {
        let norm: Vec<Vec<usize>> = subsets
            .iter()
            .map(|s| self.normalise(s))
            .collect::<Result<_>>()?;
        norm.par_iter()
            .map(|s| self.entropy_sorted(s, Par::Seq))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::Kernel;
    use crate::prior::PriorMean;

    fn toy_gp() -> Gp {
        let x: Vec<[f64; 3]> = (0..40)
            .map(|i| {
                let t = i as f64 * 0.37;
                [0.1 * t.cos(), 0.1 * t.sin(), 0.01 * i as f64]
            })
            .collect();
        let y = vec![0.0; x.len()];
        Gp::fit(Kernel::se(0.1, 2.0).unwrap(), 0.1, PriorMean::Zero, x, y).unwrap()
    }

    #[test]
    fn context_entropy_equals_direct_conditional_entropy() {
        let gp = toy_gp();
        let e: Vec<[f64; 3]> = (0..30)
            .map(|i| [0.02 * i as f64 - 0.3, 0.05, 0.1 - 0.01 * i as f64])
            .collect();
        let ctx = EntropyContext::new(&gp, &e).unwrap();
        let idx = vec![3i64, 7, 8, 20, 29, 3];
        let sub: Vec<[f64; 3]> = [3usize, 7, 8, 20, 29].iter().map(|&i| e[i]).collect();
        let h1 = ctx.entropy(&idx).unwrap();
        let h2 = gp.conditional_entropy(&sub).unwrap();
        assert!((h1 - h2).abs() < 1e-10 * h2.abs().max(1.0), "{h1} vs {h2}");
        let many = ctx.entropy_many(&[idx.clone(), vec![], vec![0]]).unwrap();
        assert_eq!(many[0], h1);
        assert_eq!(many[1], 0.0);
        assert!(ctx.entropy(&[30]).is_err());
        assert!(ctx.entropy(&[-1]).is_err());
    }

    #[test]
    fn single_point_entropy_is_gaussian_entropy() {
        let gp = toy_gp();
        let p = [[0.5, 0.5, 0.5]];
        let (_, var) = gp.predict(&p, true).unwrap();
        let h = gp.conditional_entropy(&p).unwrap();
        let expect = 0.5 * (LN_2PI_E + (var[0] + gp.noise()).ln());
        assert!((h - expect).abs() < 1e-12);
    }
}
