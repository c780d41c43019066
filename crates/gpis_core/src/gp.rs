//! Exact GP regression on R^3: fit (`K + noise I`, Cholesky, `alpha`), batched predictive mean,
//! variance and mean gradient, posterior covariance, log marginal likelihood and its gradient.
//!
//! Notation (Rasmussen & Williams, Alg. 2.1): `K_y = K(X, X) + noise I = L L^T`,
//! `alpha = K_y^{-1} (y - m(X))`; mean `m(x*) + k*^T alpha`; latent variance
//! `k(x*, x*) - |L^{-1} k*|^2`; `log p(y) = -1/2 r^T alpha - sum log L_ii - n/2 log 2 pi`.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::matmul::triangular::{matmul as tri_matmul, BlockStructure};
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::error::{GpisError, Result};
use crate::kernel::{dist2, Kernel};
use crate::linalg::{
    cholesky_jitter, cholesky_jitter_in_place, logdet_from_chol, par_big, par_cholesky,
    solve_lower_in_place,
};
use crate::prior::PriorMean;

/// Query points processed per block by the blocked (GEMM/TRSM-shaped) evaluations.
pub const BLOCK: usize = 256;

/// Target width of the right-hand-side blocks of the variance's triangular solve (see
/// [`variance_block_width`]).
pub const VARIANCE_BLOCK: usize = 512;

/// Width of the right-hand-side blocks into which [`Gp::predict`] splits `m` query points for
/// the variance: about [`VARIANCE_BLOCK`] columns, the block count rounded up to a multiple of 4
/// so that 2 or 4 threads get equal shares, and no block narrower than 64 columns. Measured on
/// the 2-core AVX-512 VM (n = 2027, m = 5524, CPU time per core): faer's sequential solve runs
/// at ~54 GFLOP/s with 256 columns and ~57 with 384-768, its DGEMM at ~58. Depends on `m` only,
/// never on the thread count, so every column's result is the same for any number of threads.
pub fn variance_block_width(m: usize) -> usize {
    let blocks = m
        .div_ceil(VARIANCE_BLOCK)
        .next_multiple_of(4)
        .min(m.div_ceil(64))
        .max(1);
    m.div_ceil(blocks).max(1)
}

/// `ln(2 pi e)`.
pub const LN_2PI_E: f64 = 2.837_877_066_409_345_3;

/// Check that every coordinate is finite; `name` is the argument's name in errors.
pub fn check_points(name: &'static str, pts: &[[f64; 3]]) -> Result<()> {
    if let Some(i) = pts.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(GpisError::InvalidArgument {
            name,
            reason: format!("row {i} contains NaN or infinite values"),
        });
    }
    Ok(())
}

/// A fitted exact Gaussian process.
#[derive(Debug, Clone)]
pub struct Gp {
    kernel: Kernel,
    noise: f64,
    prior: PriorMean,
    x: Vec<[f64; 3]>,
    y: Vec<f64>,
    resid: Vec<f64>,
    chol: Mat<f64>,
    alpha: Vec<f64>,
    jitter: f64,
}

impl Gp {
    /// Fit on training inputs `x` (n points) and targets `y` (n values).
    ///
    /// `noise` (> 0) is the variance added to the diagonal (scikit-learn's `alpha`). If
    /// `K + noise I` is not numerically positive definite, a bounded jitter is added
    /// ([`crate::linalg::JITTER_LADDER`]); see [`Gp::jitter`].
    pub fn fit(
        kernel: Kernel,
        noise: f64,
        prior: PriorMean,
        x: Vec<[f64; 3]>,
        y: Vec<f64>,
    ) -> Result<Self> {
        let kernel = Kernel::new(kernel.kind, kernel.length_scale, kernel.variance)?;
        if !(noise.is_finite() && noise > 0.0) {
            return Err(GpisError::InvalidArgument {
                name: "noise",
                reason: format!("must be finite and > 0, got {noise}"),
            });
        }
        if x.is_empty() {
            return Err(GpisError::InvalidArgument {
                name: "points",
                reason: "need at least one training point".into(),
            });
        }
        check_points("points", &x)?;
        if y.len() != x.len() {
            return Err(GpisError::InvalidArgument {
                name: "values",
                reason: format!("has {} entries for {} points", y.len(), x.len()),
            });
        }
        if let Some(i) = y.iter().position(|v| !v.is_finite()) {
            return Err(GpisError::InvalidArgument {
                name: "values",
                reason: format!("entry {i} is NaN or infinite"),
            });
        }
        let n = x.len();
        let resid: Vec<f64> = x.iter().zip(&y).map(|(p, v)| v - prior.value(p)).collect();
        // Factorised where it is built: the kernel matrix is refilled for a jittered retry
        // instead of being kept as a copy (n^2 doubles less, no copy).
        let mut chol = Mat::<f64>::zeros(n, n);
        let jitter = cholesky_jitter_in_place(
            chol.as_mut(),
            |dst| fill_kernel_matrix(&kernel, &x, noise, dst),
            par_cholesky(n),
        )?;
        let mut a = Mat::from_fn(n, 1, |i, _| resid[i]);
        crate::linalg::solve_lower_in_place(chol.as_ref(), a.as_mut(), Par::Seq);
        crate::linalg::solve_lower_transpose_in_place(chol.as_ref(), a.as_mut(), Par::Seq);
        let alpha = (0..n).map(|i| a[(i, 0)]).collect();
        Ok(Self {
            kernel,
            noise,
            prior,
            x,
            y,
            resid,
            chol,
            alpha,
            jitter,
        })
    }

    /// The kernel.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }
    /// The noise variance on the diagonal.
    pub fn noise(&self) -> f64 {
        self.noise
    }
    /// The prior mean.
    pub fn prior(&self) -> PriorMean {
        self.prior
    }
    /// Training inputs.
    pub fn points(&self) -> &[[f64; 3]] {
        &self.x
    }
    /// Training targets.
    pub fn targets(&self) -> &[f64] {
        &self.y
    }
    /// `alpha = K_y^{-1} (y - m(X))`.
    pub fn alpha(&self) -> &[f64] {
        &self.alpha
    }
    /// Extra diagonal jitter the factorisation needed (0 in the normal case).
    pub fn jitter(&self) -> f64 {
        self.jitter
    }
    /// Lower Cholesky factor `L` of `K + (noise + jitter) I`.
    pub fn cholesky(&self) -> MatRef<'_, f64> {
        self.chol.as_ref()
    }
    /// Number of training points.
    pub fn n(&self) -> usize {
        self.x.len()
    }

    /// Fill column `j` of `kt` (n x b) with `k(X, q_j)`.
    fn cross_block(&self, q: &[[f64; 3]], kt: &mut Mat<f64>) {
        for (j, qj) in q.iter().enumerate() {
            let col = kt
                .col_mut(j)
                .try_as_col_major_mut()
                .expect("owned Mat is column-major");
            self.kernel.column(&self.x, qj, col.as_slice_mut());
        }
    }

    /// Predictive mean (and, if `with_variance`, the latent variance, clamped at 0 like
    /// scikit-learn) at the query points. Blocked and parallel over blocks of points: [`BLOCK`]
    /// for the mean alone, [`variance_block_width`] for the variance, whose `n^2 m` flops are
    /// one sequential triangular solve with the block's kernel columns as right-hand sides per
    /// block, reduced at once to squared column norms (memory: one `n x width` buffer a thread).
    pub fn predict(&self, q: &[[f64; 3]], with_variance: bool) -> Result<(Vec<f64>, Vec<f64>)> {
        check_points("query", q)?;
        let m = q.len();
        let mut mean = vec![0.0; m];
        let mut var = if with_variance {
            vec![0.0; m]
        } else {
            Vec::new()
        };
        let n = self.n();
        if !with_variance {
            mean.par_chunks_mut(BLOCK)
                .zip(q.par_chunks(BLOCK))
                .for_each_init(
                    || vec![0.0; n],
                    |buf, (mo, qb)| {
                        for (o, qi) in mo.iter_mut().zip(qb) {
                            self.kernel.column(&self.x, qi, buf);
                            let s: f64 = buf.iter().zip(&self.alpha).map(|(k, a)| k * a).sum();
                            *o = s + self.prior.value(qi);
                        }
                    },
                );
            return Ok((mean, var));
        }
        let kdiag = self.kernel.diag();
        let width = variance_block_width(m);
        mean.par_chunks_mut(width)
            .zip(var.par_chunks_mut(width))
            .zip(q.par_chunks(width))
            .for_each_init(
                || Mat::<f64>::zeros(n, width),
                |kt, ((mo, vo), qb)| {
                    let b = qb.len();
                    self.cross_block(qb, kt);
                    let mut ktb = kt.as_mut().subcols_mut(0, b);
                    for (j, (o, qj)) in mo.iter_mut().zip(qb).enumerate() {
                        let col = ktb.rb().col(j).try_as_col_major().expect("column-major");
                        let s: f64 = col
                            .as_slice()
                            .iter()
                            .zip(&self.alpha)
                            .map(|(k, a)| k * a)
                            .sum();
                        *o = s + self.prior.value(qj);
                    }
                    solve_lower_in_place(self.chol.as_ref(), ktb.rb_mut(), Par::Seq);
                    for (j, o) in vo.iter_mut().enumerate() {
                        let col = ktb.rb().col(j).try_as_col_major().expect("column-major");
                        let s: f64 = col.as_slice().iter().map(|v| v * v).sum();
                        *o = (kdiag - s).max(0.0);
                    }
                },
            );
        Ok((mean, var))
    }

    /// Gradient of the predictive mean at the query points (parallel).
    pub fn mean_gradient(&self, q: &[[f64; 3]]) -> Result<Vec<[f64; 3]>> {
        check_points("query", q)?;
        Ok(q.par_iter()
            .map(|qi| {
                let mut g = self.prior.gradient(qi);
                for (xp, a) in self.x.iter().zip(&self.alpha) {
                    let d = [qi[0] - xp[0], qi[1] - xp[1], qi[2] - xp[2]];
                    let f = self
                        .kernel
                        .grad_factor_r2(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                        * a;
                    g[0] += f * d[0];
                    g[1] += f * d[1];
                    g[2] += f * d[2];
                }
                g
            })
            .collect())
    }

    /// Posterior covariance of the latent function at the query points (m x m, symmetric):
    /// `K(Q, Q) - K(Q, X) K_y^{-1} K(X, Q)`, plus `noise I` if `add_noise` (Eq. 18).
    pub fn posterior_covariance(
        &self,
        q: &[[f64; 3]],
        add_noise: bool,
        par: Par,
    ) -> Result<Mat<f64>> {
        check_points("points", q)?;
        let n = self.n();
        let m = q.len();
        let mut v = Mat::<f64>::zeros(n, m);
        v.par_col_chunks_mut(BLOCK.min(m.max(1)))
            .enumerate()
            .for_each(|(c, mut blk)| {
                let start = c * BLOCK.min(m.max(1));
                for j in 0..blk.ncols() {
                    let qj = &q[start + j];
                    let col = blk
                        .rb_mut()
                        .col_mut(j)
                        .try_as_col_major_mut()
                        .expect("column-major");
                    self.kernel.column(&self.x, qj, col.as_slice_mut());
                }
            });
        solve_lower_in_place(self.chol.as_ref(), v.as_mut(), par);
        let mut cov = Mat::<f64>::zeros(m, m);
        cov.par_col_iter_mut().enumerate().for_each(|(j, col)| {
            let col = col.try_as_col_major_mut().expect("column-major");
            self.kernel.column(q, &q[j], col.as_slice_mut());
        });
        tri_matmul(
            cov.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            v.transpose(),
            BlockStructure::Rectangular,
            v.as_ref(),
            BlockStructure::Rectangular,
            -1.0,
            par,
        );
        for j in 0..m {
            for i in 0..j {
                cov[(i, j)] = cov[(j, i)];
            }
            if add_noise {
                cov[(j, j)] += self.noise;
            }
        }
        Ok(cov)
    }

    /// Log marginal likelihood `log p(y | X, theta)` of the fitted model.
    pub fn log_marginal_likelihood(&self) -> f64 {
        let n = self.n() as f64;
        let fit: f64 = self.resid.iter().zip(&self.alpha).map(|(r, a)| r * a).sum();
        -0.5 * fit
            - 0.5 * logdet_from_chol(self.chol.as_ref())
            - 0.5 * n * (2.0 * std::f64::consts::PI).ln()
    }

    /// Gradient of the log marginal likelihood in `(log length_scale, log variance, log noise)`:
    /// `1/2 tr((alpha alpha^T - K_y^{-1}) dK_y/dtheta)`.
    pub fn log_marginal_likelihood_gradient(&self) -> [f64; 3] {
        let n = self.n();
        let par = par_big();
        let mut kinv = Mat::<f64>::zeros(n, n);
        {
            let mut buf = MemBuffer::new(faer::linalg::cholesky::llt::inverse::inverse_scratch::<
                f64,
            >(n, par));
            faer::linalg::cholesky::llt::inverse::inverse(
                kinv.as_mut(),
                self.chol.as_ref(),
                par,
                MemStack::new(&mut buf),
            );
        }
        let kinv = &kinv;
        let (gl, gv, tr) = (0..n)
            .into_par_iter()
            .map(|j| {
                let mut gl = 0.0;
                let mut gv = 0.0;
                let aj = self.alpha[j];
                // diagonal term (weight 1), r = 0
                let wjj = aj * aj - kinv[(j, j)];
                let [dl, dv] = self.kernel.grad_log_hyper_r2(0.0);
                gl += wjj * dl;
                gv += wjj * dv;
                for i in (j + 1)..n {
                    let w = 2.0 * (self.alpha[i] * aj - kinv[(i, j)]);
                    let [dl, dv] = self.kernel.grad_log_hyper_r2(dist2(&self.x[i], &self.x[j]));
                    gl += w * dl;
                    gv += w * dv;
                }
                (gl, gv, wjj)
            })
            .reduce(|| (0.0, 0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2));
        [0.5 * gl, 0.5 * gv, 0.5 * self.noise * tr]
    }

    /// Conditional entropy `H(S_c | S_t) = 1/2 ln((2 pi e)^k |Sigma|)` (Eq. 17-18, `k = |S_c|`,
    /// noise on the diagonal of `Sigma`), in nats. Zero for an empty set.
    pub fn conditional_entropy(&self, points_c: &[[f64; 3]]) -> Result<f64> {
        let k = points_c.len();
        if k == 0 {
            return Ok(0.0);
        }
        let cov = self.posterior_covariance(points_c, true, par_big())?;
        let (l, _) = cholesky_jitter(cov.as_ref(), par_cholesky(k))?;
        Ok(0.5 * (k as f64 * LN_2PI_E + logdet_from_chol(l.as_ref())))
    }

    /// Predictive mean on the tensor grid `axes[0] x axes[1] x axes[2]`, returned in C order
    /// (`index = (i * ny + j) * nz + k`). The squared-exponential kernel factorises over the axes,
    /// `k = v e_x e_y e_z`, so the grid sum becomes one GEMM per x-slab; other kernels are
    /// evaluated point by point.
    pub fn mean_on_grid(&self, axes: [&[f64]; 3]) -> Result<Vec<f64>> {
        for (name, ax) in [
            ("grid_x", axes[0]),
            ("grid_y", axes[1]),
            ("grid_z", axes[2]),
        ] {
            if ax.iter().any(|v| !v.is_finite()) {
                return Err(GpisError::InvalidArgument {
                    name,
                    reason: "contains NaN or infinite values".into(),
                });
            }
        }
        let (nx, ny, nz) = (axes[0].len(), axes[1].len(), axes[2].len());
        let n = self.n();
        let mut out = vec![0.0; nx * ny * nz];
        if out.is_empty() {
            return Ok(out);
        }
        match self.kernel.kind {
            crate::kernel::KernelKind::SquaredExponential => {
                let c = -0.5 / (self.kernel.length_scale * self.kernel.length_scale);
                let e = |ax: &[f64], d: usize| {
                    Mat::from_fn(n, ax.len(), |p, i| {
                        let t = ax[i] - self.x[p][d];
                        crate::kernel::fast_exp(c * t * t)
                    })
                };
                let ex = e(axes[0], 0);
                let ey = e(axes[1], 1);
                // ez^T: (nz x n)
                let ez_t = Mat::from_fn(nz, n, |k, p| {
                    let t = axes[2][k] - self.x[p][2];
                    crate::kernel::fast_exp(c * t * t)
                });
                let va: Vec<f64> = self
                    .alpha
                    .iter()
                    .map(|a| a * self.kernel.variance)
                    .collect();
                out.par_chunks_mut(ny * nz).enumerate().for_each_init(
                    || Mat::<f64>::zeros(n, ny),
                    |w, (i, slab)| {
                        for j in 0..ny {
                            for p in 0..n {
                                w[(p, j)] = va[p] * ex[(p, i)] * ey[(p, j)];
                            }
                        }
                        // slab (C order j*nz + k) is column-major (nz x ny).
                        let dst = faer::MatMut::from_column_major_slice_mut(slab, nz, ny);
                        faer::linalg::matmul::matmul(
                            dst,
                            Accum::Replace,
                            ez_t.as_ref(),
                            w.as_ref(),
                            1.0,
                            Par::Seq,
                        );
                        if !matches!(self.prior, PriorMean::Zero) {
                            for j in 0..ny {
                                for k in 0..nz {
                                    slab[j * nz + k] +=
                                        self.prior.value(&[axes[0][i], axes[1][j], axes[2][k]]);
                                }
                            }
                        }
                    },
                );
            }
            _ => {
                out.par_chunks_mut(nz).enumerate().for_each(|(ij, row)| {
                    let (i, j) = (ij / ny, ij % ny);
                    for (k, o) in row.iter_mut().enumerate() {
                        let qp = [axes[0][i], axes[1][j], axes[2][k]];
                        let mut s = 0.0;
                        for (xp, a) in self.x.iter().zip(&self.alpha) {
                            s += self.kernel.eval(&qp, xp) * a;
                        }
                        *o = s + self.prior.value(&qp);
                    }
                });
            }
        }
        Ok(out)
    }
}

/// `K(X, X) + noise I`, full symmetric, built in parallel over columns.
pub fn kernel_matrix(kernel: &Kernel, x: &[[f64; 3]], noise: f64) -> Mat<f64> {
    let n = x.len();
    let mut k = Mat::<f64>::zeros(n, n);
    fill_kernel_matrix(kernel, x, noise, k.as_mut());
    k
}

/// Write `K(X, X) + noise I` into `dst` (n x n, column-major), in parallel over columns.
pub fn fill_kernel_matrix(kernel: &Kernel, x: &[[f64; 3]], noise: f64, dst: MatMut<'_, f64>) {
    dst.par_col_iter_mut().enumerate().for_each(|(j, col)| {
        let col = col
            .try_as_col_major_mut()
            .expect("column-major")
            .as_slice_mut();
        kernel.column(x, &x[j], col);
        col[j] += noise;
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::KernelKind;

    fn data() -> (Vec<[f64; 3]>, Vec<f64>) {
        let x: Vec<[f64; 3]> = (0..60)
            .map(|i| {
                let t = i as f64 * 0.61;
                [0.08 * t.cos(), 0.06 * t.sin(), 0.004 * i as f64 - 0.1]
            })
            .collect();
        let y = x.iter().map(|p| (5.0 * p[0]).sin() + p[1] * p[2]).collect();
        (x, y)
    }

    fn kernels() -> Vec<Kernel> {
        vec![
            Kernel::new(KernelKind::SquaredExponential, 0.07, 1.3).unwrap(),
            Kernel::new(KernelKind::Matern52, 0.07, 1.3).unwrap(),
            Kernel::new(KernelKind::ThinPlate, 0.6, 1.3).unwrap(),
        ]
    }

    #[test]
    fn lml_gradient_matches_finite_differences() {
        let (x, y) = data();
        for k in kernels() {
            let noise = 0.02;
            let gp = Gp::fit(k, noise, PriorMean::Zero, x.clone(), y.clone()).unwrap();
            let g = gp.log_marginal_likelihood_gradient();
            let h: f64 = 1e-5;
            let lml = |l: f64, v: f64, s: f64| {
                Gp::fit(
                    Kernel::new(k.kind, l, v).unwrap(),
                    s,
                    PriorMean::Zero,
                    x.clone(),
                    y.clone(),
                )
                .unwrap()
                .log_marginal_likelihood()
            };
            let (l, v, s) = (k.length_scale, k.variance, noise);
            let fd = [
                (lml(l * h.exp(), v, s) - lml(l * (-h).exp(), v, s)) / (2.0 * h),
                (lml(l, v * h.exp(), s) - lml(l, v * (-h).exp(), s)) / (2.0 * h),
                (lml(l, v, s * h.exp()) - lml(l, v, s * (-h).exp())) / (2.0 * h),
            ];
            for d in 0..3 {
                let tol = 1e-5 * fd[d].abs().max(1.0);
                assert!(
                    (fd[d] - g[d]).abs() < tol,
                    "{:?} d={d}: fd {} vs {}",
                    k.kind,
                    fd[d],
                    g[d]
                );
            }
        }
    }

    #[test]
    fn mean_gradient_matches_finite_differences_and_grid_matches_predict() {
        let (x, y) = data();
        let prior = PriorMean::sphere([0.0, 0.0, -0.05], 0.07).unwrap();
        for k in kernels() {
            let gp = Gp::fit(k, 0.01, prior, x.clone(), y.clone()).unwrap();
            let q = [[0.03, -0.02, -0.04], [0.1, 0.05, 0.0]];
            let g = gp.mean_gradient(&q).unwrap();
            let h = 1e-6;
            for (qi, gi) in q.iter().zip(&g) {
                for d in 0..3 {
                    let (mut a, mut b) = (*qi, *qi);
                    a[d] += h;
                    b[d] -= h;
                    let (ma, _) = gp.predict(&[a], false).unwrap();
                    let (mb, _) = gp.predict(&[b], false).unwrap();
                    let fd = (ma[0] - mb[0]) / (2.0 * h);
                    assert!(
                        (fd - gi[d]).abs() < 1e-6 * fd.abs().max(1.0),
                        "{:?}",
                        k.kind
                    );
                }
            }
            let ax = [-0.1, 0.0, 0.05];
            let ay = [-0.05, 0.02];
            let az = [-0.1, -0.03, 0.0, 0.04];
            let grid = gp.mean_on_grid([&ax, &ay, &az]).unwrap();
            let mut pts: Vec<[f64; 3]> = Vec::new();
            for &a in &ax {
                for &b in &ay {
                    for &c in &az {
                        pts.push([a, b, c]);
                    }
                }
            }
            let (mean, var) = gp.predict(&pts, true).unwrap();
            let (mean_only, _) = gp.predict(&pts, false).unwrap();
            let cov = gp.posterior_covariance(&pts, false, Par::Seq).unwrap();
            for i in 0..pts.len() {
                assert!((grid[i] - mean[i]).abs() < 1e-12 * mean[i].abs().max(1.0));
                assert!((mean_only[i] - mean[i]).abs() < 1e-12 * mean[i].abs().max(1.0));
                assert!((cov[(i, i)] - var[i]).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn variance_is_bitwise_identical_for_any_thread_count() {
        let (x, y) = data();
        let gp = Gp::fit(kernels()[0], 0.01, PriorMean::Zero, x, y).unwrap();
        let q: Vec<[f64; 3]> = (0..1500)
            .map(|i| {
                let t = i as f64 * 0.37;
                [0.1 * t.sin(), 0.08 * (1.3 * t).cos(), 0.1 * (0.7 * t).sin()]
            })
            .collect();
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| gp.predict(&q, true).unwrap())
        };
        let (m1, v1) = run(1);
        for threads in [2, 3] {
            let (m, v) = run(threads);
            assert!(m.iter().zip(&m1).all(|(a, b)| a.to_bits() == b.to_bits()));
            assert!(v.iter().zip(&v1).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
        // block widths: at most VARIANCE_BLOCK, and 5524 vertices split into 12 equal shares
        for m in [0, 1, 9, 63, 64, 100, 1000, 5524, 64000] {
            let w = variance_block_width(m);
            assert!((1..=VARIANCE_BLOCK).contains(&w), "m {m}: width {w}");
        }
        assert_eq!(5524usize.div_ceil(variance_block_width(5524)), 12);
    }

    #[test]
    fn bad_inputs_are_named() {
        let (x, y) = data();
        let k = Kernel::se(0.1, 2.0).unwrap();
        let err = |r: Result<Gp>| match r {
            Err(GpisError::InvalidArgument { name, .. }) => name,
            other => panic!("expected InvalidArgument, got {other:?}"),
        };
        assert_eq!(
            err(Gp::fit(k, 0.0, PriorMean::Zero, x.clone(), y.clone())),
            "noise"
        );
        assert_eq!(
            err(Gp::fit(k, 0.1, PriorMean::Zero, vec![], vec![])),
            "points"
        );
        assert_eq!(
            err(Gp::fit(k, 0.1, PriorMean::Zero, x.clone(), y[1..].to_vec())),
            "values"
        );
        let mut xn = x.clone();
        xn[3][1] = f64::NAN;
        assert_eq!(
            err(Gp::fit(k, 0.1, PriorMean::Zero, xn, y.clone())),
            "points"
        );
        // A thin-plate radius far below the data's diameter makes K indefinite: the jitter
        // ladder is exhausted and a numerical error (not a panic) comes back.
        let tp = Kernel::new(KernelKind::ThinPlate, 0.01, 1.0).unwrap();
        assert!(matches!(
            Gp::fit(tp, 1e-9, PriorMean::Zero, x, y),
            Err(GpisError::NotPositiveDefinite { .. })
        ));
    }
}
