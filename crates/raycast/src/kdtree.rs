//! A small static k-d tree for nearest-neighbour look-ups in a point set.

use crate::error::{RaycastError, Result};
use crate::geom::{is_finite3, sub, Vec3};

/// Balanced k-d tree stored implicitly: the node of range `[lo, hi)` sits at `(lo + hi) / 2`.
#[derive(Clone, Debug)]
pub struct KdTree {
    pts: Vec<Vec3>,
    idx: Vec<u32>,
    axis: Vec<u8>,
}

/// The rows of `points` `(k, 3)` row-major, for a point index over u32 ids. Errors name
/// `points`: empty, not `(k, 3)`, more than 2^32, NaN or inf.
pub(crate) fn point_rows(points: &[f64]) -> Result<Vec<Vec3>> {
    if points.is_empty() || !points.len().is_multiple_of(3) {
        return Err(RaycastError::invalid(
            "points",
            "must be a non-empty (k, 3) array",
        ));
    }
    if points.len() / 3 > u32::MAX as usize {
        return Err(RaycastError::invalid("points", "more than 2^32 points"));
    }
    let pts: Vec<Vec3> = points.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    if pts.iter().any(|p| !is_finite3(*p)) {
        return Err(RaycastError::invalid("points", "contains NaN or inf"));
    }
    Ok(pts)
}

impl KdTree {
    /// Build over `points` `(k, 3)` row-major. Errors name `points`.
    pub fn new(points: &[f64]) -> Result<Self> {
        let pts = point_rows(points)?;
        let n = pts.len();
        let mut t = KdTree {
            idx: (0..n as u32).collect(),
            axis: vec![0; n],
            pts,
        };
        t.build(0, n);
        Ok(t)
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.pts.len()
    }

    /// Whether the tree is empty (never, by construction).
    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    fn build(&mut self, lo: usize, hi: usize) {
        if hi - lo <= 1 {
            return;
        }
        let mut mn = [f64::INFINITY; 3];
        let mut mx = [f64::NEG_INFINITY; 3];
        for &i in &self.idx[lo..hi] {
            let p = self.pts[i as usize];
            for k in 0..3 {
                mn[k] = mn[k].min(p[k]);
                mx[k] = mx[k].max(p[k]);
            }
        }
        let e = sub(mx, mn);
        let a = if e[0] >= e[1] && e[0] >= e[2] {
            0
        } else if e[1] >= e[2] {
            1
        } else {
            2
        };
        let mid = (lo + hi) / 2;
        let pts = &self.pts;
        self.idx[lo..hi].select_nth_unstable_by(mid - lo, |&x, &y| {
            pts[x as usize][a].total_cmp(&pts[y as usize][a])
        });
        self.axis[mid] = a as u8;
        self.build(lo, mid);
        self.build(mid + 1, hi);
    }

    /// Index of the point nearest to `q` (ties: the lower index).
    pub fn nearest(&self, q: Vec3) -> u32 {
        let mut best = (f64::INFINITY, u32::MAX);
        self.search(q, 0, self.pts.len(), &mut best);
        best.1
    }

    fn search(&self, q: Vec3, lo: usize, hi: usize, best: &mut (f64, u32)) {
        if lo >= hi {
            return;
        }
        let mid = (lo + hi) / 2;
        let i = self.idx[mid];
        let p = self.pts[i as usize];
        let d = sub(q, p);
        let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
        if d2 < best.0 || (d2 == best.0 && i < best.1) {
            *best = (d2, i);
        }
        if hi - lo == 1 {
            return;
        }
        let a = self.axis[mid] as usize;
        let diff = q[a] - p[a];
        let (first, second) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(q, first.0, first.1, best);
        if diff * diff <= best.0 {
            self.search(q, second.0, second.1, best);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_matches_brute_force() {
        // Deterministic pseudo-random points.
        let mut s = 12345u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let pts: Vec<f64> = (0..3000).map(|_| rnd()).collect();
        let tree = KdTree::new(&pts).unwrap();
        for _ in 0..500 {
            let q = [rnd() * 1.2 - 0.1, rnd() * 1.2 - 0.1, rnd() * 1.2 - 0.1];
            let mut bb = (f64::INFINITY, 0u32);
            for (i, c) in pts.chunks_exact(3).enumerate() {
                let d2 = (q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2) + (q[2] - c[2]).powi(2);
                if d2 < bb.0 {
                    bb = (d2, i as u32);
                }
            }
            assert_eq!(tree.nearest(q), bb.1);
        }
    }

    #[test]
    fn rejects_bad_points() {
        assert!(KdTree::new(&[]).is_err());
        assert!(KdTree::new(&[0.0, f64::NAN, 0.0]).is_err());
    }
}
