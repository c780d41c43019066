"""Transition trajectory optimisation to the goal (paper Eq. 13-16), solved by SLSQP.

Decision variables are the M waypoints theta_1..theta_M (theta_0 = ``q_start`` fixed). The cost
is Eq. 13 with linear-interpolation guidance, written for the carried object's centroid
``p(theta) = world_from_gripper(theta) @ centroid_in_gripper``: after the Algorithm-1 grasp the
jaw-tip midpoint sits on the centroid estimate, and the centroid is what the view cone (Eq. 15)
and the goal constrain. Positions enter in centimetres (``POSITION_SCALE``)::

    p_t |p(theta_M) - x_d|^2 + sum_{j<M} |p(theta_j) - x_j|^2              (Eq. 13)
    + w_goal_rotation ||R(theta_M) - R_d||_F^2 + w_path_rotation sum_{j<M} ||R(theta_j) - R_j||_F^2
    + w_smooth sum_j |theta_j - theta_{j-1}|^2

The rotation terms only exist for surrogate goals with an orientation R_d (Algorithm 2 line 3);
R_j is the slerp from the start orientation to R_d. Constraints: joint limits as bounds
(Eq. 14); the centroid inside the view cone, ``cone.signed_distance <= -cone_margin`` (Eq. 15);
the arm's collision spheres and the 8 corners of the carried object's bounding box clear of the
table box by ``table_margin`` (Eq. 16, C = max(eps - psi, 0) = 0 written as psi - eps >= 0);
and **goal reaching as a hard equality constraint** ``p(theta_M) = x_d`` (checked afterwards
against ``goal_tolerance``). Spheres or corners that already start closer than the margin keep
their start clearance as threshold (the grasp itself happens close to the table).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from scipy.optimize import Bounds, minimize
from scipy.spatial.transform import Rotation, Slerp

from .base import (
    POSITION_SCALE,
    KinCache,
    TransitionProblem,
    interpolate_joints,
    point_jacobian,
    rotation_cost,
    rotation_cost_grad,
)

__all__ = ["TransitionModel", "TransitionSettings", "TransitionSolution", "apply_overrides"]


@dataclass
class TransitionSettings:
    """Parameters of the transition SQP (paper defaults where the paper gives one).

    Attributes
    ----------
    n_waypoints : int
        M, waypoints per transition trajectory (original code: 9).
    p_t : float
        Weight of the goal term of Eq. 13 (paper: 0.5).
    w_goal_rotation, w_path_rotation : float
        Weights of the surrogate-goal orientation terms (per unit squared Frobenius distance).
    w_smooth : float
        Weight of the joint-step regulariser, per rad^2.
    cone_margin : float
        Metres the centroid must stay inside the view cone.
    table_margin : float
        eps of Eq. 16: clearance of the arm spheres and the object box from the table, metres.
    goal_tolerance : float
        Max distance of the final centroid from the goal for a feasible trajectory, metres.
    limit_tolerance : float
        Slack on joint limits accepted in checks, radians.
    maxiter : int
        SLSQP iteration cap.
    ftol : float
        SLSQP tolerance on the scaled cost.
    """

    n_waypoints: int = 9
    p_t: float = 0.5
    w_goal_rotation: float = 4.0
    w_path_rotation: float = 0.5
    w_smooth: float = 0.05
    cone_margin: float = 0.0
    table_margin: float = 0.02
    goal_tolerance: float = 0.01
    limit_tolerance: float = 1e-6
    maxiter: int = 60
    ftol: float = 1e-4


def apply_overrides(target: Any, overrides: dict[str, Any], owner: str) -> None:
    """Set dataclass fields of ``target`` from ``overrides``; unknown names -> ValueError."""
    names = {f.name for f in fields(target)}
    for key, value in overrides.items():
        if key not in names:
            raise ValueError(f"unknown {owner} setting {key!r}; known: {sorted(names)}")
        setattr(target, key, value)


@dataclass
class TransitionSolution:
    """One SQP solve. ``trajectory`` (M, 7) radians; ``cost`` scaled Eq. 13 value."""

    success: bool
    reason: str
    trajectory: np.ndarray
    cost: float
    goal_error: float
    n_iterations: int


class TransitionModel:
    """Costs, constraints, checks and goal projection for one :class:`TransitionProblem`.

    Parameters
    ----------
    problem : TransitionProblem
    settings : TransitionSettings
    """

    def __init__(self, problem: TransitionProblem, settings: TransitionSettings) -> None:
        if settings.n_waypoints < 1:
            raise ValueError("n_waypoints must be >= 1")
        self.problem = problem
        self.settings = settings
        self.kin = KinCache(problem.kin)
        self.n = self.kin.n
        self.centroid_in_gripper = problem.centroid_in_gripper
        self.corners_in_gripper = self._object_corners()
        q0 = problem.q_start
        self.start_pose = self.kin.pose(q0)
        self.start_centroid = self.centroid(q0)
        # Table clearance thresholds: the margin, or the start clearance if already closer.
        centres, radii, jacs = self.kin.spheres(q0)
        self.sphere_mask = np.abs(jacs).reshape(len(radii), -1).max(axis=1) > 1e-9 if len(
            radii) else np.zeros(0, dtype=bool)
        table = problem.table
        if len(radii):
            start_clear = np.asarray(table.signed_distance(centres), dtype=np.float64) - radii
        else:
            start_clear = np.zeros(0)
        self.sphere_threshold = np.minimum(settings.table_margin, start_clear - 0.002)
        corners_w = self._transform(self.start_pose, self.corners_in_gripper)
        if len(corners_w):
            corner_clear = np.asarray(table.signed_distance(corners_w), dtype=np.float64)
        else:
            corner_clear = np.zeros(0)
        self.corner_threshold = np.minimum(settings.table_margin, corner_clear - 0.002)
        self._last_key: bytes | None = None
        self._last: dict[str, Any] = {}

    # ---------------------------------------------------------------- geometry
    def _object_corners(self) -> np.ndarray:
        mesh = self.problem.surface_mesh
        if mesh is None or len(mesh.vertices) == 0:
            return np.zeros((0, 3))
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        corners_o = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                              for z in (lo[2], hi[2])])
        g_from_o = self.problem.gripper_from_object
        return corners_o @ g_from_o[:3, :3].T + g_from_o[:3, 3]

    @staticmethod
    def _transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
        return points @ pose[:3, :3].T + pose[:3, 3]

    def centroid(self, q: np.ndarray) -> np.ndarray:
        """(3,) carried object centroid in world at configuration q, metres."""
        pose = self.kin.pose(q)
        return pose[:3, :3] @ self.centroid_in_gripper + pose[:3, 3]

    def world_from_object(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) object pose in world at configuration q."""
        return self.kin.pose(q) @ self.problem.gripper_from_object

    def goal_pose_for(self, rotation: np.ndarray) -> np.ndarray:
        """(4, 4) gripper pose with ``rotation`` that puts the centroid on the goal."""
        pose = np.eye(4)
        pose[:3, :3] = rotation
        pose[:3, 3] = self.problem.goal_position_in_world - rotation @ self.centroid_in_gripper
        return pose

    # ---------------------------------------------------------------- checks
    def violations(self, trajectory: np.ndarray) -> dict[str, float]:
        """Worst violation (metres or radians, > 0 = violated) of each constraint family.

        Parameters
        ----------
        trajectory : (M, n) float64, radians
        """
        traj = np.asarray(trajectory, dtype=np.float64)
        lim = max(float(np.max(self.kin.lower - traj)), float(np.max(traj - self.kin.upper)), 0.0)
        poses = [self.kin.pose(q) for q in traj]
        cents = np.array([p[:3, :3] @ self.centroid_in_gripper + p[:3, 3] for p in poses])
        cone = float(np.max(np.asarray(self.problem.cone.signed_distance(cents))
                            + self.settings.cone_margin))
        table = 0.0
        if self.sphere_mask.any():
            allc, allr = [], []
            for q in traj:
                c, r, _ = self.kin.spheres(q)
                allc.append(c[self.sphere_mask])
                allr.append(r[self.sphere_mask] + self.sphere_threshold[self.sphere_mask])
            sd = np.asarray(self.problem.table.signed_distance(np.concatenate(allc)))
            table = max(table, float(np.max(np.concatenate(allr) - sd)))
        if len(self.corners_in_gripper):
            corners = np.concatenate([self._transform(p, self.corners_in_gripper) for p in poses])
            sd = np.asarray(self.problem.table.signed_distance(corners))
            thr = np.tile(self.corner_threshold, len(poses))
            table = max(table, float(np.max(thr - sd)))
        goal = float(np.linalg.norm(cents[-1] - self.problem.goal_position_in_world))
        return {"limits": lim, "cone": max(cone, 0.0), "table": max(table, 0.0), "goal": goal}

    def check(self, trajectory: np.ndarray, check_goal: bool = True) -> tuple[bool, str]:
        """Whether a trajectory satisfies Eq. 14-16 (+ goal tolerance); reason if not."""
        v = self.violations(trajectory)
        tol = 1e-3
        if v["limits"] > self.settings.limit_tolerance:
            return False, f"joint limits violated by {v['limits']:.3g} rad"
        if v["cone"] > tol:
            return False, f"object centroid leaves the view cone by {v['cone']:.3g} m"
        if v["table"] > tol:
            return False, f"table clearance violated by {v['table']:.3g} m"
        if check_goal and v["goal"] > self.settings.goal_tolerance:
            return False, f"final centroid {v['goal']:.3g} m from the goal"
        return True, ""

    def project_goal(self, q: np.ndarray, iterations: int = 8) -> tuple[np.ndarray, float]:
        """Move q so that the centroid reaches the goal (damped least squares, position only).

        Returns the projected configuration (clipped to the limits) and the remaining error
        in metres.
        """
        q = np.clip(np.array(q, dtype=np.float64), self.kin.lower, self.kin.upper)
        goal = self.problem.goal_position_in_world
        err = np.inf
        for _ in range(iterations):
            pose, jac = self.kin.frame(q)
            p = pose[:3, :3] @ self.centroid_in_gripper + pose[:3, 3]
            e = goal - p
            err = float(np.linalg.norm(e))
            if err < 0.2 * self.settings.goal_tolerance:
                break
            jp = point_jacobian(jac, pose[:3, 3], p)
            dq = jp.T @ np.linalg.solve(jp @ jp.T + 1e-4 * np.eye(3), e)
            q = np.clip(q + dq, self.kin.lower, self.kin.upper)
        else:
            err = float(np.linalg.norm(goal - self.centroid(q)))
        return q, err

    # ---------------------------------------------------------------- SQP
    def _evaluate(self, x: np.ndarray, goal_rotation: np.ndarray | None,
                  guide_rotations: np.ndarray | None) -> dict[str, Any]:
        key = x.tobytes() + (b"" if goal_rotation is None else goal_rotation.tobytes())
        if key == self._last_key:
            return self._last
        s = self.settings
        m, n = s.n_waypoints, self.n
        traj = x.reshape(m, n)
        inv2 = 1.0 / POSITION_SCALE**2
        goal = self.problem.goal_position_in_world
        p0 = self.start_centroid
        cost = 0.0
        grad = np.zeros((m, n))
        cents = np.zeros((m, 3))
        cjacs = np.zeros((m, 3, n))
        poses, jacs = [], []
        for j in range(m):
            pose, jac = self.kin.frame(traj[j])
            poses.append(pose)
            jacs.append(jac)
            c = pose[:3, :3] @ self.centroid_in_gripper + pose[:3, 3]
            cents[j] = c
            cjacs[j] = point_jacobian(jac, pose[:3, 3], c)
            if j == m - 1:
                target, weight = goal, s.p_t
            else:
                target, weight = p0 + (goal - p0) * (j + 1) / m, 1.0
            r = c - target
            cost += weight * inv2 * float(r @ r)
            grad[j] += 2.0 * weight * inv2 * (cjacs[j].T @ r)
            if goal_rotation is not None and guide_rotations is not None:
                rt = goal_rotation if j == m - 1 else guide_rotations[j]
                w = s.w_goal_rotation if j == m - 1 else s.w_path_rotation
                if w > 0:
                    cost += w * rotation_cost(pose[:3, :3], rt)
                    grad[j] += w * rotation_cost_grad(pose[:3, :3], rt, jac[3:])
        if s.w_smooth > 0:
            prev = np.vstack([self.problem.q_start[None], traj[:-1]])
            d = traj - prev
            cost += s.w_smooth * float(np.sum(d * d))
            grad += 2.0 * s.w_smooth * d
            grad[:-1] -= 2.0 * s.w_smooth * d[1:]
        # inequality constraints g(x) >= 0, scaled to centimetres
        ineq, ineq_jac = [], []
        cone = self.problem.cone
        sd = np.asarray(cone.signed_distance(cents), dtype=np.float64)
        gd = np.asarray(cone.gradient(cents), dtype=np.float64)
        for j in range(m):
            row = np.zeros((m, n))
            row[j] = -(gd[j] @ cjacs[j]) / POSITION_SCALE
            ineq.append(-(sd[j] + s.cone_margin) / POSITION_SCALE)
            ineq_jac.append(row.ravel())
        table = self.problem.table
        mask = self.sphere_mask
        if mask.any():
            sph = [self.kin.spheres(q) for q in traj]
            centres = np.concatenate([c[mask] for c, _, _ in sph])
            sdt = np.asarray(table.signed_distance(centres), dtype=np.float64)
            gdt = np.asarray(table.gradient(centres), dtype=np.float64)
            k = int(mask.sum())
            for j, (_, r, jsph) in enumerate(sph):
                rr = r[mask] + self.sphere_threshold[mask]
                js = jsph[mask]
                for i in range(k):
                    row = np.zeros((m, n))
                    row[j] = (gdt[j * k + i] @ js[i]) / POSITION_SCALE
                    ineq.append((sdt[j * k + i] - rr[i]) / POSITION_SCALE)
                    ineq_jac.append(row.ravel())
        if len(self.corners_in_gripper):
            for j in range(m):
                pts = self._transform(poses[j], self.corners_in_gripper)
                sdc = np.asarray(table.signed_distance(pts), dtype=np.float64)
                gdc = np.asarray(table.gradient(pts), dtype=np.float64)
                for i, pt in enumerate(pts):
                    row = np.zeros((m, n))
                    row[j] = (gdc[i] @ point_jacobian(jacs[j], poses[j][:3, 3], pt)) / (
                        POSITION_SCALE)
                    ineq.append((sdc[i] - self.corner_threshold[i]) / POSITION_SCALE)
                    ineq_jac.append(row.ravel())
        eq = (cents[-1] - goal) / POSITION_SCALE
        eq_jac = np.zeros((3, m, n))
        eq_jac[:, -1, :] = cjacs[-1] / POSITION_SCALE
        self._last_key = key
        self._last = {
            "cost": cost,
            "grad": grad.ravel(),
            "ineq": np.asarray(ineq),
            "ineq_jac": np.asarray(ineq_jac),
            "eq": eq,
            "eq_jac": eq_jac.reshape(3, m * n),
        }
        return self._last

    def guide_rotations(self, goal_rotation: np.ndarray) -> np.ndarray:
        """(M-1, 3, 3) slerp from the start gripper orientation towards ``goal_rotation``."""
        m = self.settings.n_waypoints
        key = Rotation.from_matrix(np.stack([self.start_pose[:3, :3], goal_rotation]))
        times = np.arange(1, m, dtype=np.float64) / m
        return Slerp([0.0, 1.0], key)(times).as_matrix().reshape(-1, 3, 3)

    def initial_guess(self, goal_rotation: np.ndarray | None) -> np.ndarray:
        """(M, n) joint interpolation from q_start to an IK solution of the goal pose."""
        rot = self.start_pose[:3, :3] if goal_rotation is None else goal_rotation
        q_goal, _ = self.problem.kin.ik(self.goal_pose_for(rot), q_seed=self.problem.q_start)
        q_goal = np.clip(np.asarray(q_goal, dtype=np.float64), self.kin.lower, self.kin.upper)
        q_goal, _ = self.project_goal(q_goal)
        return interpolate_joints(self.problem.q_start, q_goal, self.settings.n_waypoints)

    def solve(self, goal_rotation: np.ndarray | None = None,
              initial: np.ndarray | None = None) -> TransitionSolution:
        """Solve Eq. 13-16 by SLSQP.

        Parameters
        ----------
        goal_rotation : (3, 3) float64 or None
            Orientation of the surrogate goal for the gripper (Alg. 2 line 3); ``None`` means
            no orientation terms (goal-directed baseline).
        initial : (M, n) float64 or None
            Initial trajectory; default :meth:`initial_guess`.
        """
        s = self.settings
        m, n = s.n_waypoints, self.n
        guides = None if goal_rotation is None else self.guide_rotations(goal_rotation)
        x0 = (self.initial_guess(goal_rotation) if initial is None
              else np.asarray(initial, dtype=np.float64)).reshape(m * n)
        x0 = np.clip(x0, np.tile(self.kin.lower, m), np.tile(self.kin.upper, m))
        bounds = Bounds(np.tile(self.kin.lower, m), np.tile(self.kin.upper, m))

        def ev(x: np.ndarray) -> dict[str, Any]:
            return self._evaluate(np.asarray(x, dtype=np.float64), goal_rotation, guides)

        constraints = [
            {"type": "ineq", "fun": lambda x: ev(x)["ineq"], "jac": lambda x: ev(x)["ineq_jac"]},
            {"type": "eq", "fun": lambda x: ev(x)["eq"], "jac": lambda x: ev(x)["eq_jac"]},
        ]
        res = minimize(lambda x: ev(x)["cost"], x0, jac=lambda x: ev(x)["grad"],
                       method="SLSQP", bounds=bounds, constraints=constraints,
                       options={"maxiter": s.maxiter, "ftol": s.ftol})
        traj = np.clip(res.x.reshape(m, n), self.kin.lower, self.kin.upper)
        ok, reason = self.check(traj)
        goal_err = float(np.linalg.norm(self.centroid(traj[-1])
                                        - self.problem.goal_position_in_world))
        if not ok:
            reason = f"SLSQP ({res.message}): {reason}"
        return TransitionSolution(ok, reason, traj, float(ev(traj.ravel())["cost"]), goal_err,
                                  int(res.get("nit", 0)))
