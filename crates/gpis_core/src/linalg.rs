//! Dense linear-algebra helpers on faer: Cholesky with bounded jitter escalation, log-determinant,
//! triangular solves, and a parallelism policy.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::prelude::ReborrowMut;
use faer::{Mat, MatMut, MatRef, Par};

use crate::error::{GpisError, Result};

/// Relative jitter ladder: jitter `= mean(diag) * JITTER_LADDER[i]`, tried in order after the plain
/// factorisation fails. Bounded: after the last step the factorisation reports
/// [`GpisError::NotPositiveDefinite`].
pub const JITTER_LADDER: [f64; 6] = [1e-12, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6];

/// Parallelism for a large standalone operation: rayon with its global thread count (1 thread ->
/// sequential).
pub fn par_big() -> Par {
    if rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

/// In-place lower Cholesky factorisation of `a` (only its lower triangle is read). The strictly
/// upper triangle is zeroed on success. Returns `false` if a pivot is not positive.
fn try_cholesky(mut a: MatMut<'_, f64>, par: Par) -> bool {
    let n = a.nrows();
    let mut buf = MemBuffer::new(cholesky_in_place_scratch::<f64>(n, par, Default::default()));
    let ok = cholesky_in_place(
        a.rb_mut(),
        Default::default(),
        par,
        MemStack::new(&mut buf),
        Default::default(),
    )
    .is_ok();
    if ok {
        for j in 1..n {
            for i in 0..j {
                a[(i, j)] = 0.0;
            }
        }
        // A pivot that is tiny but positive passes the factorisation yet leaves a useless factor;
        // treat non-finite factors as failure too.
        for i in 0..n {
            if !a[(i, i)].is_finite() || a[(i, i)] <= 0.0 {
                return false;
            }
        }
    }
    ok
}

/// Lower Cholesky factor of the symmetric matrix `a` (lower triangle read), with bounded jitter
/// escalation. Returns the factor and the jitter that had to be added to the diagonal (0 if none).
pub fn cholesky_jitter(a: MatRef<'_, f64>, par: Par) -> Result<(Mat<f64>, f64)> {
    let n = a.nrows();
    if n == 0 {
        return Ok((Mat::zeros(0, 0), 0.0));
    }
    if (0..n).any(|j| (j..n).any(|i| !a[(i, j)].is_finite())) {
        return Err(GpisError::InvalidArgument {
            name: "matrix",
            reason: "contains NaN or infinite entries".into(),
        });
    }
    let mut l = a.to_owned();
    if try_cholesky(l.as_mut(), par) {
        return Ok((l, 0.0));
    }
    let scale = ((0..n).map(|i| a[(i, i)].abs()).sum::<f64>() / n as f64).max(f64::MIN_POSITIVE);
    let mut last = 0.0;
    for rel in JITTER_LADDER {
        let jitter = rel * scale;
        last = jitter;
        l.copy_from(a);
        for i in 0..n {
            l[(i, i)] += jitter;
        }
        if try_cholesky(l.as_mut(), par) {
            return Ok((l, jitter));
        }
    }
    Err(GpisError::NotPositiveDefinite { max_jitter: last })
}

/// `log det(A)` from its lower Cholesky factor.
pub fn logdet_from_chol(l: MatRef<'_, f64>) -> f64 {
    2.0 * (0..l.nrows()).map(|i| l[(i, i)].ln()).sum::<f64>()
}

/// Solve `L X = B` in place (`L` lower triangular).
pub fn solve_lower_in_place(l: MatRef<'_, f64>, b: MatMut<'_, f64>, par: Par) {
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, b, par);
}

/// Solve `L^T X = B` in place (`L` lower triangular).
pub fn solve_lower_transpose_in_place(l: MatRef<'_, f64>, b: MatMut<'_, f64>, par: Par) {
    faer::linalg::triangular_solve::solve_upper_triangular_in_place(l.transpose(), b, par);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_logdet_matches_closed_form() {
        // A = [[4, 2], [2, 3]]: det = 8.
        let a = Mat::from_fn(2, 2, |i, j| [[4.0, 2.0], [2.0, 3.0]][i][j]);
        let (l, jitter) = cholesky_jitter(a.as_ref(), Par::Seq).unwrap();
        assert_eq!(jitter, 0.0);
        let ld = logdet_from_chol(l.as_ref());
        assert!((ld - 8f64.ln()).abs() < 1e-14);
    }

    #[test]
    fn jitter_escalation_rescues_semidefinite_and_fails_on_indefinite() {
        // Rank-one PSD matrix: needs jitter.
        let a = Mat::from_fn(3, 3, |_, _| 1.0);
        let (l, jitter) = cholesky_jitter(a.as_ref(), Par::Seq).unwrap();
        assert!(jitter > 0.0);
        assert!(l[(0, 0)] > 0.0);
        // Indefinite: eigenvalues 3 and -1.
        let b = Mat::from_fn(2, 2, |i, j| if i == j { 1.0 } else { 2.0 });
        match cholesky_jitter(b.as_ref(), Par::Seq) {
            Err(e @ GpisError::NotPositiveDefinite { max_jitter }) => {
                assert!(max_jitter > 0.0);
                assert!(e.to_string().contains("raise `noise`"), "{e}");
            }
            other => panic!("expected NotPositiveDefinite, got {other:?}"),
        }
    }
}
