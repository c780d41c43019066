//! The inner step of registering a rendered model to a measured depth frame (the robot
//! registration of `recon.selffilter.register_robot`): projective association of the model's
//! points with the frame and the Huber-weighted point-to-plane normal equations, in one pass.
//!
//! Model points `x` (normals `n`, camera frame of the render) are moved by `rel` (current
//! camera frame from the render's), projected into the measured frame (pixel = the nearest
//! integer, ties to even, as numpy's `rint`), and matched to the measured point of that pixel
//! when the depths differ by less than `gate`. For a match with residual
//! `r = n . (p - x)` and Huber weight `w = min(1, huber / max(|r|, 1e-12))`, the twist
//! `(omega, v)` has Jacobian row `[x x n, n]`; the sums are `J^T W J`, `J^T W r` and `r^2`.
//!
//! Points are summed in fixed chunks whose partial sums are added in order, so the result does
//! not depend on the number of threads.

use rayon::prelude::*;

use crate::camera::Pinhole;
use crate::error::{FusionError, Result};

/// Points per parallel chunk (partial sums are added in chunk order).
const CHUNK: usize = 4096;

/// Sums of the matched points (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct NormalEquations {
    /// `J^T W J`, row-major 6 x 6, twist order `(omega, v)`.
    pub jtj: [[f64; 6]; 6],
    /// `J^T W r`.
    pub jtr: [f64; 6],
    /// Number of matched points.
    pub n: usize,
    /// Sum of the squared (unweighted) residuals of the matches.
    pub sum_sq: f64,
}

impl NormalEquations {
    fn zero() -> Self {
        NormalEquations {
            jtj: [[0.0; 6]; 6],
            jtr: [0.0; 6],
            n: 0,
            sum_sq: 0.0,
        }
    }

    fn add(mut self, o: &NormalEquations) -> Self {
        for i in 0..6 {
            for j in 0..6 {
                self.jtj[i][j] += o.jtj[i][j];
            }
            self.jtr[i] += o.jtr[i];
        }
        self.n += o.n;
        self.sum_sq += o.sum_sq;
        self
    }
}

/// `round` half to even (numpy's `rint`).
fn rint(x: f64) -> f64 {
    x.round_ties_even()
}

/// The normal equations of `points` / `normals` moved by `rel` (row-major 3 x 4
/// `[R | t]`) against `depth` (row-major `cam.height x cam.width`; non-finite or <= 0 =
/// invalid), matches within `gate` metres, Huber threshold `huber` metres.
///
/// Errors name the argument: lengths of `depth`, `points` and `normals`, non-positive or
/// non-finite `gate` and `huber`, a non-finite `rel`.
pub fn point_to_plane_normal_equations(
    depth: &[f64],
    cam: &Pinhole,
    points: &[[f64; 3]],
    normals: &[[f64; 3]],
    rel: &[[f64; 4]; 3],
    gate: f64,
    huber: f64,
) -> Result<NormalEquations> {
    if depth.len() != cam.width * cam.height {
        return Err(FusionError::invalid(
            "depth",
            format!(
                "{} pixels for a {}x{} camera",
                depth.len(),
                cam.width,
                cam.height
            ),
        ));
    }
    if normals.len() != points.len() {
        return Err(FusionError::invalid(
            "normals",
            format!("{} normals for {} points", normals.len(), points.len()),
        ));
    }
    for (name, v) in [("gate", gate), ("huber", huber)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(FusionError::invalid(
                name,
                format!("must be finite and > 0, got {v}"),
            ));
        }
    }
    if rel.iter().flatten().any(|x| !x.is_finite()) {
        return Err(FusionError::invalid("rel", "contains NaN or inf"));
    }
    let (w, h) = (cam.width as f64, cam.height as f64);
    let one = |x: &[f64; 3], nm: &[f64; 3], acc: &mut NormalEquations| {
        let mut xc = [0.0; 3];
        let mut nc = [0.0; 3];
        for r in 0..3 {
            xc[r] = rel[r][0] * x[0] + rel[r][1] * x[1] + rel[r][2] * x[2] + rel[r][3];
            nc[r] = rel[r][0] * nm[0] + rel[r][1] * nm[1] + rel[r][2] * nm[2];
        }
        if !(xc[2] > 0.0) {
            return;
        }
        let u = rint(xc[0] / xc[2] * cam.fx + cam.cx);
        let v = rint(xc[1] / xc[2] * cam.fy + cam.cy);
        if !(u >= 0.0 && u < w && v >= 0.0 && v < h) {
            return;
        }
        let z = depth[v as usize * cam.width + u as usize];
        if !(z.is_finite() && z > 0.0 && (z - xc[2]).abs() < gate) {
            return;
        }
        let p = [(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z];
        let res = nc[0] * (p[0] - xc[0]) + nc[1] * (p[1] - xc[1]) + nc[2] * (p[2] - xc[2]);
        let wt = (huber / res.abs().max(1e-12)).min(1.0);
        let jac = [
            xc[1] * nc[2] - xc[2] * nc[1],
            xc[2] * nc[0] - xc[0] * nc[2],
            xc[0] * nc[1] - xc[1] * nc[0],
            nc[0],
            nc[1],
            nc[2],
        ];
        for i in 0..6 {
            for j in 0..6 {
                acc.jtj[i][j] += wt * jac[i] * jac[j];
            }
            acc.jtr[i] += wt * res * jac[i];
        }
        acc.n += 1;
        acc.sum_sq += res * res;
    };
    let partial: Vec<NormalEquations> = points
        .par_chunks(CHUNK)
        .zip(normals.par_chunks(CHUNK))
        .map(|(xs, ns)| {
            let mut acc = NormalEquations::zero();
            for (x, nm) in xs.iter().zip(ns) {
                one(x, nm, &mut acc);
            }
            acc
        })
        .collect();
    Ok(partial
        .iter()
        .fold(NormalEquations::zero(), |a, b| a.add(b)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rint_rounds_half_to_even() {
        for (x, want) in [
            (0.5, 0.0),
            (1.5, 2.0),
            (2.5, 2.0),
            (-0.5, -0.0),
            (2.4, 2.0),
            (-1.5, -2.0),
        ] {
            assert_eq!(rint(x), want, "{x}");
        }
    }

    /// A plane z = 1 seen head-on; the model is the same plane moved 5 mm towards the camera:
    /// every residual is 5 mm, the Jacobian's translation part is the normal (0, 0, -1).
    #[test]
    fn plane_offset_gives_the_analytic_normal_equations() {
        let cam = Pinhole::new(100.0, 100.0, 15.5, 11.5, 32, 24).unwrap();
        let depth = vec![1.0; 32 * 24];
        let mut points = Vec::new();
        for v in 2..22 {
            for u in 2..30 {
                let z = 0.995;
                points.push([
                    (u as f64 - 15.5) / 100.0 * z,
                    (v as f64 - 11.5) / 100.0 * z,
                    z,
                ]);
            }
        }
        let normals = vec![[0.0, 0.0, -1.0]; points.len()];
        let rel = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ];
        let ne = point_to_plane_normal_equations(&depth, &cam, &points, &normals, &rel, 0.01, 0.01)
            .unwrap();
        assert_eq!(ne.n, points.len());
        let n = points.len() as f64;
        assert!((ne.sum_sq - n * 0.005f64.powi(2)).abs() < 1e-12);
        // residual n . (p - x) = -1 * (1 - 0.995) = -0.005 for every point; weight 1
        assert!((ne.jtr[5] - n * 0.005).abs() < 1e-9, "{:?}", ne.jtr);
        assert!((ne.jtj[5][5] - n).abs() < 1e-9);
        // a gate below the offset rejects every match
        let none =
            point_to_plane_normal_equations(&depth, &cam, &points, &normals, &rel, 0.004, 0.01)
                .unwrap();
        assert_eq!((none.n, none.sum_sq), (0, 0.0));
    }

    #[test]
    fn bad_input_names_the_argument() {
        let cam = Pinhole::new(100.0, 100.0, 15.5, 11.5, 32, 24).unwrap();
        let rel = [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ];
        let p = [[0.0, 0.0, 1.0]];
        let d = vec![1.0; 32 * 24];
        let err = |r: Result<NormalEquations>| r.unwrap_err().to_string();
        assert!(err(point_to_plane_normal_equations(
            &d[1..],
            &cam,
            &p,
            &p,
            &rel,
            0.1,
            0.1
        ))
        .contains("`depth`"));
        assert!(err(point_to_plane_normal_equations(
            &d,
            &cam,
            &p,
            &[],
            &rel,
            0.1,
            0.1
        ))
        .contains("`normals`"));
        assert!(err(point_to_plane_normal_equations(
            &d,
            &cam,
            &p,
            &p,
            &rel,
            f64::NAN,
            0.1
        ))
        .contains("`gate`"));
        assert!(err(point_to_plane_normal_equations(
            &d, &cam, &p, &p, &rel, 0.1, 0.0
        ))
        .contains("`huber`"));
        let mut bad = rel;
        bad[1][3] = f64::INFINITY;
        assert!(err(point_to_plane_normal_equations(
            &d, &cam, &p, &p, &bad, 0.1, 0.1
        ))
        .contains("`rel`"));
    }
}
