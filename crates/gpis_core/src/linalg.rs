//! Dense linear-algebra helpers on faer: Cholesky with bounded jitter escalation, log-determinant,
//! triangular solves, and a parallelism policy.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::prelude::{Reborrow, ReborrowMut};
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

/// Visit the lower triangle (diagonal included) of `a` in memory order: by columns if `a` is
/// column-major, by rows otherwise (a row-major view of a C-order buffer), so that the O(n^2)
/// checks and clean-ups around the factorisation stream through memory.
fn for_each_lower(a: MatRef<'_, f64>, mut f: impl FnMut(usize, usize, f64) -> bool) -> bool {
    let n = a.nrows();
    if a.row_stride() == 1 {
        (0..n).all(|j| (j..n).all(|i| f(i, j, a[(i, j)])))
    } else {
        (0..n).all(|i| (0..=i).all(|j| f(i, j, a[(i, j)])))
    }
}

/// Zero the strictly upper triangle of `a`, in memory order (see [`for_each_lower`]).
fn zero_upper(mut a: MatMut<'_, f64>) {
    let n = a.nrows();
    if a.row_stride() == 1 {
        for j in 1..n {
            for i in 0..j {
                a[(i, j)] = 0.0;
            }
        }
    } else {
        for i in 0..n {
            for j in (i + 1)..n {
                a[(i, j)] = 0.0;
            }
        }
    }
}

/// Below this size a Cholesky factorisation runs on one thread ([`par_cholesky`]).
pub const CHOLESKY_PAR_MIN: usize = 1500;

/// Parallelism for a Cholesky factorisation of size `n`: sequential below [`CHOLESKY_PAR_MIN`],
/// else [`par_big`]. faer's blocked factorisation synchronises its threads at every 128-column
/// step; at n = 1000 on the shared 2-core VM one thread beat two in every run (27.5 against
/// 11-19 GFLOP/s at load 2.5-5, and 12.9 against 5.3 on 2026-12-13). Above it two threads win
/// only when the second core is free: on the quiet VM (2026-12-17 09:41) 61.8 GFLOP/s at
/// n = 4000 on two threads against numpy's 38.3, but under load one thread did better (see
/// benches/README.md, "GPIS").
pub fn par_cholesky(n: usize) -> Par {
    if n < CHOLESKY_PAR_MIN {
        Par::Seq
    } else {
        par_big()
    }
}

/// In-place lower Cholesky factorisation of `a` (only its lower triangle is read; any strides).
/// The strictly upper triangle is zeroed on success. Returns `false` if a pivot is not positive.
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
    // A pivot that is tiny but positive passes the factorisation yet leaves a useless factor;
    // treat non-finite factors as failure too.
    if !(ok && (0..n).all(|i| a[(i, i)].is_finite() && a[(i, i)] > 0.0)) {
        return false;
    }
    zero_upper(a);
    true
}

/// Lower Cholesky factor, in place, of the symmetric matrix that `fill` writes into `a` (only
/// the lower triangle is read; `a` may have any strides, e.g. a row-major view of a C-order
/// buffer), with bounded jitter escalation ([`JITTER_LADDER`]). `fill` is called once, and again
/// before each jittered retry, so no copy of the input is kept. Returns the jitter that had to be
/// added to the diagonal (0 if none); on success `a` holds `L` with a zero upper triangle.
pub fn cholesky_jitter_in_place(
    mut a: MatMut<'_, f64>,
    fill: impl Fn(MatMut<'_, f64>),
    par: Par,
) -> Result<f64> {
    let n = a.nrows();
    if n != a.ncols() {
        return Err(GpisError::InvalidArgument {
            name: "matrix",
            reason: format!("must be square, got {} x {}", n, a.ncols()),
        });
    }
    if n == 0 {
        return Ok(0.0);
    }
    fill(a.rb_mut());
    let mut scale = 0.0;
    if !for_each_lower(a.rb(), |i, j, v| {
        if i == j {
            scale += v.abs();
        }
        v.is_finite()
    }) {
        return Err(GpisError::InvalidArgument {
            name: "matrix",
            reason: "contains NaN or infinite entries".into(),
        });
    }
    if try_cholesky(a.rb_mut(), par) {
        return Ok(0.0);
    }
    let scale = (scale / n as f64).max(f64::MIN_POSITIVE);
    let mut last = 0.0;
    for rel in JITTER_LADDER {
        let jitter = rel * scale;
        last = jitter;
        fill(a.rb_mut());
        for i in 0..n {
            a[(i, i)] += jitter;
        }
        if try_cholesky(a.rb_mut(), par) {
            return Ok(jitter);
        }
    }
    Err(GpisError::NotPositiveDefinite { max_jitter: last })
}

/// Lower Cholesky factor of the symmetric matrix `a` (lower triangle read), with bounded jitter
/// escalation. Returns the factor and the jitter that had to be added to the diagonal (0 if none).
pub fn cholesky_jitter(a: MatRef<'_, f64>, par: Par) -> Result<(Mat<f64>, f64)> {
    let n = a.nrows();
    let mut l = Mat::<f64>::zeros(n, n);
    let jitter = cholesky_jitter_in_place(l.as_mut(), |mut d| d.copy_from(a), par)?;
    Ok((l, jitter))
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
    fn a_non_square_matrix_is_an_argument_error_not_a_panic() {
        let mut a = Mat::<f64>::zeros(3, 2);
        let err = cholesky_jitter_in_place(a.as_mut(), |_| {}, Par::Seq).unwrap_err();
        assert!(
            matches!(err, GpisError::InvalidArgument { name: "matrix", .. }),
            "{err:?}"
        );
    }

    #[test]
    fn in_place_on_a_row_major_view_matches_column_major_and_reads_the_lower_triangle_only() {
        let n = 150; // > faer's block size, so the blocked path runs
        let b = Mat::from_fn(n, n, |i, j| ((i * 7 + j * 13) % 17) as f64 / 17.0 - 0.5);
        let mut a = Mat::<f64>::zeros(n, n);
        faer::linalg::matmul::matmul(
            a.as_mut(),
            faer::Accum::Replace,
            &b,
            b.transpose(),
            1.0,
            Par::Seq,
        );
        for i in 0..n {
            a[(i, i)] += 1.0;
        }
        let (l, jitter) = cholesky_jitter(a.as_ref(), Par::Seq).unwrap();
        assert_eq!(jitter, 0.0);
        // independent check: L L^T reproduces A, and the upper triangle is zero
        let mut llt = Mat::<f64>::zeros(n, n);
        faer::linalg::matmul::matmul(
            llt.as_mut(),
            faer::Accum::Replace,
            &l,
            l.transpose(),
            1.0,
            Par::Seq,
        );
        for j in 0..n {
            for i in 0..n {
                assert!((llt[(i, j)] - a[(i, j)]).abs() < 1e-12);
                if i < j {
                    assert_eq!(l[(i, j)], 0.0);
                }
            }
        }
        // a C-order buffer viewed row-major, with garbage (NaN) in the unread upper triangle
        let mut buf = vec![0.0; n * n];
        let view = MatMut::from_column_major_slice_mut(&mut buf, n, n).transpose_mut();
        let fill = |mut d: MatMut<'_, f64>| {
            for j in 0..n {
                for i in 0..n {
                    d[(i, j)] = if i >= j { a[(i, j)] } else { f64::NAN };
                }
            }
        };
        assert_eq!(
            cholesky_jitter_in_place(view, fill, Par::rayon(2)).unwrap(),
            0.0
        );
        for i in 0..n {
            for j in 0..n {
                assert!((buf[i * n + j] - l[(i, j)]).abs() < 1e-13, "({i}, {j})");
            }
        }
        // NaN in the lower triangle is an argument error, not a panic
        let mut bad = a.clone();
        bad[(n - 1, 3)] = f64::NAN;
        assert!(matches!(
            cholesky_jitter(bad.as_ref(), Par::Seq),
            Err(GpisError::InvalidArgument { name: "matrix", .. })
        ));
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
