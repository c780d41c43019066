//! Eq. 13-16 of the transition SQP for one trajectory of M waypoints, and the constraint
//! violations of many: the arithmetic of `recon.planning.transition.TransitionModel`
//! (`_evaluate`, `_constraint_values`, `violations_batch`), positions in centimetres.

use rayon::prelude::*;

use crate::kin::{Chain, ChainState};
use crate::sdf::{TableBox, ViewCone};
use crate::{check, cross, dot, m3, sub, PlanError, Result, V3};

/// `recon.planning.base.POSITION_SCALE`: metres per unit of the SQP's positions.
const POSITION_SCALE: f64 = 0.01;

/// Everything fixed for one transition problem.
#[derive(Clone, Debug)]
pub struct TransitionSpec {
    pub chain: Chain,
    pub cone: ViewCone,
    pub table: TableBox,
    /// Waypoints M.
    pub m: usize,
    pub p_t: f64,
    pub w_smooth: f64,
    pub w_path_rotation: f64,
    pub w_goal_rotation: f64,
    pub cone_margin: f64,
    pub q_start: Vec<f64>,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    pub start_centroid: V3,
    pub goal: V3,
    pub centroid_in_gripper: V3,
    /// Indices of the spheres that take part (the moving ones), their radii and thresholds.
    pub spheres: Vec<usize>,
    pub sphere_radius: Vec<f64>,
    pub sphere_threshold: Vec<f64>,
    /// Object-box corners in the gripper frame and their thresholds.
    pub corners: Vec<V3>,
    pub corner_threshold: Vec<f64>,
}

/// The SQP's view of one trajectory (`TransitionModel._evaluate`'s dict). Matrices row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Evaluation {
    pub cost: f64,
    /// `(M n)`.
    pub grad: Vec<f64>,
    /// `(M n)`: Gauss-Newton estimate of the cost Hessian's diagonal.
    pub hdiag: Vec<f64>,
    /// Active inequality values `(k)` and Jacobian `(k, M n)`, in the row-major order of the
    /// active mask.
    pub ineq: Vec<f64>,
    pub ineq_jac: Vec<f64>,
    /// Goal equality `(3)` and its Jacobian `(3, M n)`.
    pub eq: [f64; 3],
    pub eq_jac: Vec<f64>,
    /// All inequality values `(M, c)`; the midpoint column is +inf without midpoints.
    pub all_ineq: Vec<f64>,
}

/// Worst violation of each constraint family per trajectory (metres / radians, >= 0 except
/// `goal`, the final centroid's distance from the goal).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Violations {
    pub limits: Vec<f64>,
    pub cone: Vec<f64>,
    pub table: Vec<f64>,
    pub goal: Vec<f64>,
}

/// Kinematics of one configuration: centroid, its Jacobian columns, spheres and corners.
struct Kin {
    st: ChainState,
    cent: V3,
    cjac: Vec<V3>,
}

/// Values `(c)` and gradient columns `(c, n)` of one waypoint's constraints (metres).
struct Cons {
    vals: Vec<f64>,
    grads: Vec<Vec<f64>>,
}

/// The transition kernel: a validated [`TransitionSpec`].
#[derive(Clone, Debug)]
pub struct TransitionKernel {
    s: TransitionSpec,
}

impl TransitionKernel {
    /// Validate the spec's lengths (errors name the field).
    pub fn new(s: TransitionSpec) -> Result<Self> {
        let n = s.chain.n();
        if s.m == 0 {
            return Err(PlanError::invalid("n_waypoints", "must be >= 1"));
        }
        check(&s.q_start, n, "q_start")?;
        check(&s.lower, n, "lower")?;
        check(&s.upper, n, "upper")?;
        let k = s.spheres.len();
        if s.spheres.iter().any(|&i| i >= s.chain.n_spheres()) {
            return Err(PlanError::invalid("spheres", "index out of range"));
        }
        check(&s.sphere_radius, k, "sphere_radius")?;
        check(&s.sphere_threshold, k, "sphere_threshold")?;
        check(&s.corner_threshold, s.corners.len(), "corner_threshold")?;
        for (name, v) in [
            ("start_centroid", s.start_centroid),
            ("goal", s.goal),
            ("centroid_in_gripper", s.centroid_in_gripper),
        ] {
            check(&v, 3, name)?;
        }
        let weights = [s.p_t, s.w_smooth, s.w_path_rotation, s.w_goal_rotation];
        check(&weights, 4, "weights")?;
        check(&[s.cone_margin], 1, "cone_margin")?;
        let corners = s.corners.as_flattened();
        check(corners, corners.len(), "corners")?;
        Ok(TransitionKernel { s })
    }

    /// Waypoints M.
    pub fn n_waypoints(&self) -> usize {
        self.s.m
    }

    /// Joints n.
    pub fn n(&self) -> usize {
        self.s.chain.n()
    }

    /// Constraint columns per waypoint: cone, cone at the segment midpoint, spheres, corners.
    pub fn n_columns(&self) -> usize {
        2 + self.s.spheres.len() + self.s.corners.len()
    }

    fn kin(&self, q: &[f64]) -> Kin {
        let st = self.s.chain.eval(q);
        let cent = st.gripper_point(self.s.centroid_in_gripper);
        let cjac = (0..self.n()).map(|i| st.point_column(i, cent)).collect();
        Kin { st, cent, cjac }
    }

    /// Cone value `-(sd + margin)` and gradient `-scale (grad sd)^T J` of a centroid.
    fn cone_cons(&self, k: &Kin, scale: f64) -> (f64, Vec<f64>) {
        let (sd, g) = self.s.cone.eval(k.cent);
        let grad = k.cjac.iter().map(|c| -scale * dot(g, *c)).collect();
        (-(sd + self.s.cone_margin), grad)
    }

    /// Table value and gradient of a point attached after `joints` joints.
    fn table_cons(&self, st: &ChainState, p: V3, joints: usize, offset: f64) -> (f64, Vec<f64>) {
        let (sd, g) = self.s.table.eval(p);
        let grad = (0..self.n())
            .map(|i| {
                if i < joints {
                    dot(g, st.point_column(i, p))
                } else {
                    0.0
                }
            })
            .collect();
        (sd - offset, grad)
    }

    /// One waypoint's constraints; `mid` is the kinematics of the segment's midpoint.
    fn constraints(&self, k: &Kin, mid: Option<&Kin>) -> Cons {
        let n = self.n();
        let (v, g) = self.cone_cons(k, 1.0);
        let mut vals = vec![v];
        let mut grads = vec![g];
        match mid {
            Some(mk) => {
                let (v, g) = self.cone_cons(mk, 0.5);
                vals.push(v);
                grads.push(g);
            }
            None => {
                vals.push(f64::INFINITY);
                grads.push(vec![0.0; n]);
            }
        }
        for (j, &si) in self.s.spheres.iter().enumerate() {
            let c = self.s.chain.sphere_centre(&k.st, si);
            let joints = self.s.chain.sphere_joints(si);
            let (sd, g) = self.table_cons(&k.st, c, joints, 0.0);
            vals.push(sd - self.s.sphere_radius[j] - self.s.sphere_threshold[j]);
            grads.push(g);
        }
        for (j, &x) in self.s.corners.iter().enumerate() {
            let p = k.st.gripper_point(x);
            let (v, g) = self.table_cons(&k.st, p, n, self.s.corner_threshold[j]);
            vals.push(v);
            grads.push(g);
        }
        Cons { vals, grads }
    }

    fn check_x(&self, x: &[f64]) -> Result<()> {
        check(x, self.s.m * self.n(), "x")
    }

    /// Kinematics of the waypoints and (with `midpoints`) of the segment midpoints.
    fn kinematics(&self, x: &[f64], midpoints: bool) -> (Vec<Kin>, Option<Vec<Kin>>) {
        let n = self.n();
        let way: Vec<Kin> = x.chunks_exact(n).map(|q| self.kin(q)).collect();
        let mids = midpoints.then(|| {
            (0..self.s.m)
                .map(|j| {
                    let prev = if j == 0 {
                        &self.s.q_start[..]
                    } else {
                        &x[(j - 1) * n..j * n]
                    };
                    let q: Vec<f64> = (0..n).map(|i| 0.5 * (prev[i] + x[j * n + i])).collect();
                    self.kin(&q)
                })
                .collect()
        });
        (way, mids)
    }

    /// All inequality values `(M, c)` with the midpoints (`_constraint_values(_kinematics(x))`),
    /// in centimetres.
    pub fn constraint_values(&self, x: &[f64]) -> Result<Vec<f64>> {
        self.check_x(x)?;
        let (way, mids) = self.kinematics(x, true);
        let mids = mids.expect("midpoints requested");
        Ok(way
            .iter()
            .zip(&mids)
            .flat_map(|(k, mk)| self.constraints(k, Some(mk)).vals)
            .map(|v| v / POSITION_SCALE)
            .collect())
    }

    /// Cost, gradient and Hessian diagonal of Eq. 13 (+ rotation and smoothness terms).
    fn cost(&self, x: &[f64], way: &[Kin], rot_targets: Option<&[f64]>, e: &mut Evaluation) {
        let (m, n, s) = (self.s.m, self.n(), &self.s);
        let inv2 = 1.0 / (POSITION_SCALE * POSITION_SCALE);
        let (p0, goal) = (s.start_centroid, s.goal);
        let mut cost = 0.0;
        for (j, k) in way.iter().enumerate() {
            let frac = (j + 1) as f64 / m as f64;
            let w = if j + 1 == m { s.p_t } else { 1.0 };
            let target: V3 = std::array::from_fn(|a| p0[a] + frac * (goal[a] - p0[a]));
            let res = sub(k.cent, target);
            cost += w * dot(res, res);
            for i in 0..n {
                e.grad[j * n + i] = 2.0 * inv2 * w * dot(k.cjac[i], res);
                e.hdiag[j * n + i] = 2.0 * inv2 * w * dot(k.cjac[i], k.cjac[i]) + 4.0 * s.w_smooth;
            }
        }
        cost *= inv2;
        if let Some(rt) = rot_targets {
            for (j, k) in way.iter().enumerate() {
                let wr = if j + 1 == m {
                    s.w_goal_rotation
                } else {
                    s.w_path_rotation
                };
                let t = m3(&rt[9 * j..9 * j + 9]);
                let r = &k.st.pose_r;
                let mut fro = 0.0;
                let mut axis = [0.0; 3];
                for c in 0..3 {
                    let (rc, tc) = ([r[0][c], r[1][c], r[2][c]], [t[0][c], t[1][c], t[2][c]]);
                    let d = sub(rc, tc);
                    fro += dot(d, d);
                    axis = crate::add(axis, cross(rc, tc));
                }
                cost += wr * fro;
                for i in 0..n {
                    let w = k.st.w[i];
                    e.grad[j * n + i] -= 2.0 * wr * dot(w, axis);
                    e.hdiag[j * n + i] += 4.0 * wr * dot(w, w);
                }
            }
        }
        if s.w_smooth > 0.0 {
            for j in 0..m {
                for i in 0..n {
                    let prev = if j == 0 {
                        s.q_start[i]
                    } else {
                        x[(j - 1) * n + i]
                    };
                    let d = x[j * n + i] - prev;
                    cost += s.w_smooth * d * d;
                    e.grad[j * n + i] += 2.0 * s.w_smooth * d;
                    if j > 0 {
                        e.grad[(j - 1) * n + i] -= 2.0 * s.w_smooth * d;
                    }
                }
            }
        }
        e.cost = cost;
    }

    /// `TransitionModel._evaluate`: `x (M n)`, `rot_targets (M, 3, 3)` (the slerp guides then the
    /// goal rotation; `None` for no rotation terms), `active (M, c)` row-major.
    pub fn evaluate(
        &self,
        x: &[f64],
        rot_targets: Option<&[f64]>,
        active: &[bool],
    ) -> Result<Evaluation> {
        self.check_x(x)?;
        let (m, n, c) = (self.s.m, self.n(), self.n_columns());
        if let Some(rt) = rot_targets {
            check(rt, 9 * m, "rot_targets")?;
        }
        if active.len() != m * c {
            return Err(PlanError::invalid(
                "active",
                format!("expected {m} x {c} flags, got {}", active.len()),
            ));
        }
        let with_mid = (0..m).any(|j| active[j * c + 1]);
        let (way, mids) = self.kinematics(x, with_mid);
        let mut e = Evaluation {
            grad: vec![0.0; m * n],
            hdiag: vec![0.0; m * n],
            ..Default::default()
        };
        self.cost(x, &way, rot_targets, &mut e);
        let cons: Vec<Cons> = (0..m)
            .map(|j| self.constraints(&way[j], mids.as_ref().map(|v| &v[j])))
            .collect();
        for j in 0..m {
            for col in 0..c {
                e.all_ineq.push(cons[j].vals[col] / POSITION_SCALE);
                if !active[j * c + col] {
                    continue;
                }
                e.ineq.push(cons[j].vals[col] / POSITION_SCALE);
                let mut row = vec![0.0; m * n];
                let g = &cons[j].grads[col];
                for i in 0..n {
                    row[j * n + i] = g[i] / POSITION_SCALE;
                    if col == 1 && j > 0 {
                        row[(j - 1) * n + i] = g[i] / POSITION_SCALE;
                    }
                }
                e.ineq_jac.extend_from_slice(&row);
            }
        }
        let last = &way[m - 1];
        e.eq = std::array::from_fn(|a| (last.cent[a] - self.s.goal[a]) / POSITION_SCALE);
        e.eq_jac = vec![0.0; 3 * m * n];
        for a in 0..3 {
            for i in 0..n {
                e.eq_jac[a * m * n + (m - 1) * n + i] = last.cjac[i][a] / POSITION_SCALE;
            }
        }
        Ok(e)
    }

    /// Worst violation of one trajectory `(M n)`; the cone and table also at `substeps` interior
    /// configurations of every segment when `substeps > 0`.
    fn violation(&self, traj: &[f64], substeps: usize) -> [f64; 4] {
        let (n, s) = (self.n(), &self.s);
        let mut lim = f64::NEG_INFINITY;
        for (i, &q) in traj.iter().enumerate() {
            lim = lim.max(s.lower[i % n] - q).max(q - s.upper[i % n]);
        }
        let (mut cone, mut table) = (f64::NEG_INFINITY, 0.0f64);
        let mut last_cent = [0.0; 3];
        let mut q = vec![0.0; n];
        for j in 0..s.m {
            let end = &traj[j * n..(j + 1) * n];
            let prev = if j == 0 {
                &s.q_start[..]
            } else {
                &traj[(j - 1) * n..j * n]
            };
            for f in 1..=substeps + 1 {
                if substeps == 0 {
                    q.copy_from_slice(end);
                } else {
                    let frac = f as f64 / (substeps + 1) as f64;
                    for i in 0..n {
                        q[i] = prev[i] + frac * (end[i] - prev[i]);
                    }
                }
                let st = s.chain.eval(&q);
                let cent = st.gripper_point(s.centroid_in_gripper);
                cone = cone.max(s.cone.eval(cent).0 + s.cone_margin);
                for (k, &si) in s.spheres.iter().enumerate() {
                    let sd = s.table.eval(s.chain.sphere_centre(&st, si)).0;
                    table = table.max(s.sphere_radius[k] + s.sphere_threshold[k] - sd);
                }
                for (k, &x) in s.corners.iter().enumerate() {
                    let sd = s.table.eval(st.gripper_point(x)).0;
                    table = table.max(s.corner_threshold[k] - sd);
                }
                last_cent = cent;
            }
        }
        let goal = sub(last_cent, s.goal);
        [
            lim.max(0.0),
            cone.max(0.0),
            table.max(0.0),
            dot(goal, goal).sqrt(),
        ]
    }

    /// `TransitionModel.violations_batch` of B trajectories `(B, M, n)` (in parallel over the
    /// trajectories; each result depends on its own trajectory only). No trajectories give
    /// empty results.
    pub fn violations(&self, trajs: &[f64], substeps: usize) -> Result<Violations> {
        let per = self.s.m * self.n();
        if !trajs.len().is_multiple_of(per) {
            return Err(PlanError::invalid(
                "trajectories",
                format!(
                    "{} values are not a whole number of ({}, {}) trajectories",
                    trajs.len(),
                    self.s.m,
                    self.n()
                ),
            ));
        }
        if trajs.iter().any(|v| !v.is_finite()) {
            return Err(PlanError::invalid("trajectories", "contains NaN or inf"));
        }
        let rows: Vec<[f64; 4]> = trajs
            .par_chunks_exact(per)
            .map(|t| self.violation(t, substeps))
            .collect();
        Ok(Violations {
            limits: rows.iter().map(|r| r[0]).collect(),
            cone: rows.iter().map(|r| r[1]).collect(),
            table: rows.iter().map(|r| r[2]).collect(),
            goal: rows.iter().map(|r| r[3]).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3-joint spatial arm (axes z, y, x through (0,0,0), (0.3,0,0), (0.6,0,0)), gripper at
    /// (0.8,0,0); the camera at (0.6,0,-1) looking along +z; the table's top at z = -0.2.
    fn spec() -> TransitionSpec {
        let grip = [
            1., 0., 0., 0.8, 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
        ];
        let chain = Chain::new(
            &[0.0; 3],
            &[0., 0., 1., 0., 1., 0., 1., 0., 0.],
            &[0., 0., 0., 0.3, 0., 0., 0.6, 0., 0.],
            &grip,
            &[0.3, 0., 0., 0.6, 0., 0.],
            &[1, 2],
        )
        .unwrap();
        let wc = [
            1., 0., 0., 0.6, 0., 1., 0., 0., 0., 0., 1., -1., 0., 0., 0., 1.,
        ];
        let cw = [
            1., 0., 0., -0.6, 0., 1., 0., 0., 0., 0., 1., 1., 0., 0., 0., 1.,
        ];
        let cone = ViewCone::new(&wc, &cw, std::f64::consts::FRAC_PI_4, 0.1, 3.0).unwrap();
        let table = TableBox::new(&[0.5, 0.0, -0.3], &[1.0, 1.0, 0.1]).unwrap();
        TransitionSpec {
            chain,
            cone,
            table,
            m: 3,
            p_t: 0.5,
            w_smooth: 0.05,
            w_path_rotation: 0.5,
            w_goal_rotation: 4.0,
            cone_margin: 0.01,
            q_start: vec![0.0; 3],
            lower: vec![-2.0; 3],
            upper: vec![2.0; 3],
            start_centroid: [0.82, 0.0, 0.03],
            goal: [0.7, 0.2, 0.1],
            centroid_in_gripper: [0.02, 0.0, 0.03],
            spheres: vec![0, 1],
            sphere_radius: vec![0.05, 0.05],
            sphere_threshold: vec![0.01, 0.01],
            corners: vec![[0.05, 0.05, -0.05], [-0.05, 0.0, 0.02]],
            corner_threshold: vec![0.01, 0.01],
        }
    }

    /// Rotation targets `(M, 9)`: rotations about z by 0.1, 0.2, 0.3.
    fn rot_targets() -> Vec<f64> {
        (1..=3)
            .flat_map(|j| {
                let (s, c) = (0.1 * j as f64).sin_cos();
                [c, -s, 0., s, c, 0., 0., 0., 1.]
            })
            .collect()
    }

    fn x0() -> Vec<f64> {
        (0..9).map(|i| 0.15 * ((i + 1) as f64).sin()).collect()
    }

    #[test]
    fn cost_and_jacobians_match_central_differences() {
        let k = TransitionKernel::new(spec()).unwrap();
        let (m, n, c) = (3, 3, k.n_columns());
        let rt = rot_targets();
        let active = vec![true; m * c];
        let x = x0();
        let e = k.evaluate(&x, Some(&rt), &active).unwrap();
        assert_eq!(e.ineq.len(), m * c);
        assert!(e.ineq.iter().all(|v| v.is_finite()));
        let h = 1e-6;
        for i in 0..m * n {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[i] += h;
            xm[i] -= h;
            let a = k.evaluate(&xp, Some(&rt), &active).unwrap();
            let b = k.evaluate(&xm, Some(&rt), &active).unwrap();
            let fd = (a.cost - b.cost) / (2.0 * h);
            let tol = 1e-5 * (1.0 + e.grad[i].abs());
            assert!(
                (fd - e.grad[i]).abs() < tol,
                "grad[{i}]: {fd} vs {}",
                e.grad[i]
            );
            for r in 0..e.ineq.len() {
                let fd = (a.ineq[r] - b.ineq[r]) / (2.0 * h);
                let jac = e.ineq_jac[r * m * n + i];
                assert!(
                    (fd - jac).abs() < 1e-5 * (1.0 + jac.abs()),
                    "ineq {r}, x {i}"
                );
            }
            for r in 0..3 {
                let fd = (a.eq[r] - b.eq[r]) / (2.0 * h);
                let jac = e.eq_jac[r * m * n + i];
                assert!((fd - jac).abs() < 1e-5 * (1.0 + jac.abs()), "eq {r}, x {i}");
            }
        }
        // without the midpoints' kinematics the midpoint column is +inf with a zero row
        let mut no_mid = active.clone();
        for j in 0..m {
            no_mid[j * c + 1] = false;
        }
        let e2 = k.evaluate(&x, None, &no_mid).unwrap();
        assert_eq!(e2.ineq.len(), m * (c - 1));
        assert!((0..m).all(|j| e2.all_ineq[j * c + 1] == f64::INFINITY));
    }

    #[test]
    fn constraint_values_at_the_reference_pose_are_the_closed_form() {
        let k = TransitionKernel::new(spec()).unwrap();
        let c = k.n_columns();
        let v = k.constraint_values(&[0.0; 9]).unwrap();
        // centroid (0.82, 0, 0.03): camera (0.22, 0, 1.03), slant distance (r - z) / sqrt(2)
        let sd = (0.22 - 1.03) / 2f64.sqrt();
        let cone = -(sd + 0.01) / POSITION_SCALE;
        // spheres at z = 0, 0.2 above the table top; corners at z = -0.05 and 0.02
        let expect = [
            cone,
            cone,
            (0.2 - 0.05 - 0.01) / POSITION_SCALE,
            (0.2 - 0.05 - 0.01) / POSITION_SCALE,
            (0.15 - 0.01) / POSITION_SCALE,
            (0.22 - 0.01) / POSITION_SCALE,
        ];
        assert_eq!(c, expect.len());
        for j in 0..3 {
            for (col, e) in expect.iter().enumerate() {
                let got = v[j * c + col];
                assert!(
                    (got - e).abs() < 1e-9,
                    "waypoint {j} column {col}: {got} vs {e}"
                );
            }
        }
        let viol = k.violations(&[0.0; 9], 2).unwrap();
        let goal = ((0.82f64 - 0.7).powi(2) + 0.2f64.powi(2) + (0.03f64 - 0.1).powi(2)).sqrt();
        assert_eq!(
            (viol.limits[0], viol.cone[0], viol.table[0]),
            (0.0, 0.0, 0.0)
        );
        assert!((viol.goal[0] - goal).abs() < 1e-12);
    }

    #[test]
    fn empty_batches_and_bad_input() {
        let k = TransitionKernel::new(spec()).unwrap();
        assert_eq!(k.violations(&[], 3).unwrap(), Violations::default());
        let e = k.violations(&[0.0; 10], 3).unwrap_err();
        assert!(e.to_string().contains("`trajectories`"));
        for (f, name) in [
            (
                (|s: &mut TransitionSpec| s.cone_margin = f64::NAN) as fn(&mut TransitionSpec),
                "`cone_margin`",
            ),
            (|s| s.corners[1][2] = f64::INFINITY, "`corners`"),
            (|s| s.p_t = f64::NAN, "`weights`"),
            (|s| s.spheres[0] = 2, "`spheres`"),
        ] {
            let mut s = spec();
            f(&mut s);
            let e = TransitionKernel::new(s).unwrap_err();
            assert!(e.to_string().contains(name), "{e}");
        }
    }
}
