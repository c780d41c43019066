//! A serial chain of revolute joints as a product of exponentials (Lynch & Park ch. 4):
//! `T(q) = exp([S_1] dq_1) ... exp([S_n] dq_n) T(q_ref)`, `dq = q - q_ref`, the same model as
//! `recon.planning.kinematics.PoeModel` (which identifies it from the kinematics interface).

use crate::{add, check, cross, m3, mm, mv, sub, v3, PlanError, Result, M3, V3};

/// The identified arm: joint axes and axis points at `q_ref`, the gripper pose at `q_ref` and
/// the collision spheres (centre at `q_ref`, number of joints that move it).
#[derive(Clone, Debug)]
pub struct Chain {
    q_ref: Vec<f64>,
    points: Vec<V3>,
    axes: Vec<V3>,
    /// `[K]` and `[K]^2` of every unit axis (Rodrigues: `R = I + sin [K] + (1 - cos) [K]^2`).
    k1: Vec<M3>,
    k2: Vec<M3>,
    grip_r: M3,
    grip_p: V3,
    sphere_ref: Vec<V3>,
    sphere_count: Vec<usize>,
}

/// The chain evaluated at one configuration.
#[derive(Clone, Debug)]
pub struct ChainState {
    /// Rotations and translations of `G_0 = I .. G_n` (`G_i` = product of the first i
    /// exponentials).
    pub rot: Vec<M3>,
    pub tr: Vec<V3>,
    /// World axis and axis point of every joint.
    pub w: Vec<V3>,
    pub o: Vec<V3>,
    /// world_from_gripper.
    pub pose_r: M3,
    pub pose_p: V3,
}

fn skew(a: V3) -> M3 {
    [[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]
}

impl Chain {
    /// `q_ref (n)`, `axes (n, 3)` unit, `points (n, 3)`, `gripper_ref (4, 4)` row-major,
    /// `sphere_ref (s, 3)`, `sphere_count (s)` (each <= n). Errors name the argument.
    pub fn new(
        q_ref: &[f64],
        axes: &[f64],
        points: &[f64],
        gripper_ref: &[f64],
        sphere_ref: &[f64],
        sphere_count: &[usize],
    ) -> Result<Self> {
        let n = q_ref.len();
        if n == 0 {
            return Err(PlanError::invalid("q_ref", "needs at least one joint"));
        }
        check(q_ref, n, "q_ref")?;
        check(axes, 3 * n, "axes")?;
        check(points, 3 * n, "points")?;
        check(gripper_ref, 16, "gripper_ref")?;
        let s = sphere_count.len();
        check(sphere_ref, 3 * s, "sphere_ref")?;
        if sphere_count.iter().any(|&k| k > n) {
            return Err(PlanError::invalid(
                "sphere_count",
                "a count exceeds the joints",
            ));
        }
        let axes: Vec<V3> = axes.chunks_exact(3).map(v3).collect();
        if axes
            .iter()
            .any(|a| (crate::dot(*a, *a).sqrt() - 1.0).abs() > 1e-6)
        {
            return Err(PlanError::invalid("axes", "axes must be unit vectors"));
        }
        let k1: Vec<M3> = axes.iter().map(|&a| skew(a)).collect();
        let k2 = k1.iter().map(|k| mm(k, k)).collect();
        let g = gripper_ref;
        Ok(Chain {
            q_ref: q_ref.to_vec(),
            points: points.chunks_exact(3).map(v3).collect(),
            axes,
            k1,
            k2,
            grip_r: m3(&[g[0], g[1], g[2], g[4], g[5], g[6], g[8], g[9], g[10]]),
            grip_p: [g[3], g[7], g[11]],
            sphere_ref: sphere_ref.chunks_exact(3).map(v3).collect(),
            sphere_count: sphere_count.to_vec(),
        })
    }

    /// Number of joints.
    pub fn n(&self) -> usize {
        self.q_ref.len()
    }

    /// Number of collision spheres.
    pub fn n_spheres(&self) -> usize {
        self.sphere_count.len()
    }

    /// The chain at configuration `q` (length n, not checked here).
    pub fn eval(&self, q: &[f64]) -> ChainState {
        let n = self.n();
        let mut rot = Vec::with_capacity(n + 1);
        let mut tr = Vec::with_capacity(n + 1);
        rot.push([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        tr.push([0.0; 3]);
        for i in 0..n {
            let a = q[i] - self.q_ref[i];
            let (s, c) = (a.sin(), 1.0 - a.cos());
            let (k1, k2) = (&self.k1[i], &self.k2[i]);
            let mut ri = [[0.0; 3]; 3];
            for r in 0..3 {
                for col in 0..3 {
                    let eye = if r == col { 1.0 } else { 0.0 };
                    ri[r][col] = eye + s * k1[r][col] + c * k2[r][col];
                }
            }
            let ti = sub(self.points[i], mv(&ri, self.points[i]));
            tr.push(add(mv(&rot[i], ti), tr[i]));
            rot.push(mm(&rot[i], &ri));
        }
        let w: Vec<V3> = (0..n).map(|i| mv(&rot[i], self.axes[i])).collect();
        let o: Vec<V3> = (0..n)
            .map(|i| add(mv(&rot[i], self.points[i]), tr[i]))
            .collect();
        let pose_r = mm(&rot[n], &self.grip_r);
        let pose_p = add(mv(&rot[n], self.grip_p), tr[n]);
        ChainState {
            rot,
            tr,
            w,
            o,
            pose_r,
            pose_p,
        }
    }

    /// Centre of sphere `k` at the state.
    pub fn sphere_centre(&self, st: &ChainState, k: usize) -> V3 {
        let j = self.sphere_count[k];
        add(mv(&st.rot[j], self.sphere_ref[k]), st.tr[j])
    }

    /// Number of joints that move sphere `k`.
    pub fn sphere_joints(&self, k: usize) -> usize {
        self.sphere_count[k]
    }
}

impl ChainState {
    /// Jacobian column `i` (linear part) of a point `p` carried by a link after joint `i`:
    /// `w_i x (p - o_i)`.
    #[inline]
    pub fn point_column(&self, i: usize, p: V3) -> V3 {
        cross(self.w[i], sub(p, self.o[i]))
    }

    /// `pose_r @ x + pose_p`: a point given in the gripper frame, in the world.
    #[inline]
    pub fn gripper_point(&self, x: V3) -> V3 {
        add(mv(&self.pose_r, x), self.pose_p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A planar 2-link arm (z axes through (0,0,0) and (1,0,0)), gripper at (2,0,0).
    fn planar() -> Chain {
        let g = [
            1., 0., 0., 2., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
        ];
        Chain::new(
            &[0.0, 0.0],
            &[0., 0., 1., 0., 0., 1.],
            &[0., 0., 0., 1., 0., 0.],
            &g,
            &[1.0, 0.0, 0.5],
            &[1],
        )
        .unwrap()
    }

    #[test]
    fn planar_arm_matches_the_closed_form() {
        let c = planar();
        let (a, b) = (0.3f64, -0.7f64);
        let st = c.eval(&[a, b]);
        let x = a.cos() + (a + b).cos();
        let y = a.sin() + (a + b).sin();
        assert!((st.pose_p[0] - x).abs() < 1e-14 && (st.pose_p[1] - y).abs() < 1e-14);
        assert!((st.pose_r[0][0] - (a + b).cos()).abs() < 1e-14);
        let s = c.sphere_centre(&st, 0);
        assert!((s[0] - a.cos()).abs() < 1e-14 && (s[1] - a.sin()).abs() < 1e-14);
        assert!((s[2] - 0.5).abs() < 1e-14);
        // Jacobian of the tip: d/da = (-y, x), d/db = (-sin(a+b), cos(a+b))
        let j0 = st.point_column(0, st.pose_p);
        let j1 = st.point_column(1, st.pose_p);
        assert!((j0[0] + y).abs() < 1e-14 && (j0[1] - x).abs() < 1e-14);
        assert!((j1[0] + (a + b).sin()).abs() < 1e-14 && (j1[1] - (a + b).cos()).abs() < 1e-14);
    }

    #[test]
    fn bad_arguments_are_named() {
        let e = Chain::new(&[0.0], &[0., 0., 2.], &[0.; 3], &[0.; 16], &[], &[]).unwrap_err();
        assert!(e.to_string().contains("`axes`"));
        let e = Chain::new(&[f64::NAN], &[0., 0., 1.], &[0.; 3], &[0.; 16], &[], &[]);
        assert!(e.unwrap_err().to_string().contains("`q_ref`"));
        let e = Chain::new(&[0.0], &[0., 0., 1.], &[0.; 3], &[0.; 16], &[0.; 3], &[2]);
        assert!(e.unwrap_err().to_string().contains("`sphere_count`"));
    }
}
