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
(Eq. 14); the centroid inside the view cone, ``cone.signed_distance <= -cone_margin`` (Eq. 15),
at every waypoint and at the midpoint of every segment (the arm moves by linear joint
interpolation, and one segment can swing the object out of view between two waypoints that are
in it); the arm's collision spheres and the 8 corners of the carried object's bounding box
clear of the table box by ``table_margin`` (Eq. 16, C = max(eps - psi, 0) = 0 written as
psi - eps >= 0);
and **goal reaching as a hard equality constraint** ``p(theta_M) = x_d`` (checked afterwards
against ``goal_tolerance``). Spheres or corners that already start closer than the margin keep
their start clearance as threshold (the grasp itself happens close to the table).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from recon.settings import check_integer, check_non_negative, check_positive
from recon.spatial import cross3
from recon.validation import as_array, invalid

from .base import (
    POSITION_SCALE,
    KinCache,
    TransitionProblem,
    interpolate_joints,
    solve_slsqp,
)


def _points_jacobian(jacs: np.ndarray, origins: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(m, k, 3, n) Jacobians of points (m, k, 3) rigidly attached to frames with Jacobians
    (m, 6, n) and origins (m, 3): ``J_lin + omega x (p - o)``."""
    r = points - origins[:, None, :]                      # (m, k, 3)
    w = jacs[:, None, 3:, :]                              # (m, 1, 3, n)
    rr = r[..., :, None]                                  # (m, k, 3, 1)
    cross = np.stack([w[..., 1, :] * rr[..., 2, :] - w[..., 2, :] * rr[..., 1, :],
                      w[..., 2, :] * rr[..., 0, :] - w[..., 0, :] * rr[..., 2, :],
                      w[..., 0, :] * rr[..., 1, :] - w[..., 1, :] * rr[..., 0, :]], axis=-2)
    return jacs[:, None, :3, :] + cross


__all__ = ["TransitionModel", "TransitionSettings", "TransitionSolution"]


@dataclass(frozen=True)
class TransitionSettings:
    """Parameters of the transition SQP (config ``[transition]``; paper defaults where given).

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
    activation_distance : float
        Table constraints with more clearance than this (metres) along the whole trajectory
        are left out of the QP (all are checked on the result).
    max_rounds : int
        SLSQP solves of the active-set loop (constraints that came close are added).
    maxiter : int
        SLSQP iteration cap (the seeds only need feasibility and diversity, not precision).
    ftol : float
        SLSQP tolerance on the scaled cost (squared centimetres).
    check_substeps : int
        Configurations inside each segment (linear joint interpolation, the segment from
        ``q_start`` included) where :meth:`TransitionModel.check` and the CEM's feasibility test
        also require the view cone and the table clearance; 0 checks the waypoints only.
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
    activation_distance: float = 0.10
    max_rounds: int = 2
    maxiter: int = 12
    ftol: float = 1e-3
    check_substeps: int = 3

    def __post_init__(self) -> None:
        check_positive(self, "n_waypoints", "goal_tolerance", "max_rounds", "maxiter", "ftol")
        check_non_negative(self, "p_t", "w_goal_rotation", "w_path_rotation", "w_smooth",
                           "table_margin", "limit_tolerance", "activation_distance",
                           "check_substeps")
        check_integer(self, "check_substeps")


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
    use_kernel : bool
        Evaluate with the Rust :class:`recon._core.TransitionKernel` where it applies (see
        :meth:`_make_kernel`); False keeps the numpy reference everywhere.
    """

    def __init__(self, problem: TransitionProblem, settings: TransitionSettings,
                 use_kernel: bool = True) -> None:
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
        self._last_key: tuple[Any, ...] | None = None
        self._last: dict[str, Any] = {}
        self.kernel = self._make_kernel() if use_kernel else None

    def _make_kernel(self) -> Any:
        """``recon._core.TransitionKernel``: :meth:`_evaluate`, :meth:`constraint_values` and
        :meth:`violations_batch` in Rust (one call instead of a few hundred numpy operations),
        when the arm is the identified product-of-exponentials model and the cone and table are
        :mod:`recon.geometry`'s; otherwise None (numpy, the reference)."""
        args = self._kernel_args()
        if args is None:
            return None
        from recon import _core

        return _core.TransitionKernel(*args)

    def _kernel_args(self) -> tuple[Any, ...] | None:
        """The arguments of ``recon._core.TransitionKernel`` for this model (flattened
        lists), or None where the kernel does not apply (see :meth:`_make_kernel`)."""
        from recon.geometry import TableBox, ViewCone

        model, cone, table = self.kin.model, self.problem.cone, self.problem.table
        if model is None or type(cone) is not ViewCone or type(table) is not TableBox:
            return None

        def flat(a: Any) -> list[float]:
            return np.asarray(a, dtype=np.float64).ravel().tolist()

        s, mask = self.settings, self.sphere_mask
        wfc = np.asarray(cone.world_from_camera, dtype=np.float64)
        return (
            (flat(model.q_ref), flat(model.axes), flat(model.points), flat(model.gripper_ref),
             flat(model.sphere_ref), [int(k) for k in model.sphere_count]),
            (flat(wfc), flat(np.linalg.inv(wfc)), float(cone.half_angle), float(cone.near),
             float(cone.far)),
            (flat(table.centre), flat(table.half_extents)),
            (s.p_t, s.w_smooth, s.w_path_rotation, s.w_goal_rotation, s.cone_margin),
            s.n_waypoints, flat(self.problem.q_start), (flat(self.kin.lower), flat(self.kin.upper)),
            (flat(self.start_centroid), flat(self.problem.goal_position_in_world),
             flat(self.centroid_in_gripper)),
            ([int(i) for i in np.nonzero(mask)[0]], flat(model.sphere_radii[mask]),
             flat(self.sphere_threshold[mask])),
            (flat(self.corners_in_gripper), flat(self.corner_threshold)),
        )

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
        v = self.violations_batch(np.asarray(trajectory, dtype=np.float64)[None])
        return {k: float(a[0]) for k, a in v.items()}

    def _trajectories(self, trajectories: Any) -> np.ndarray:
        """(B, M, n) float64, finite, M >= 1; else a ValueError naming ``trajectories``."""
        trajs = as_array(trajectories, "trajectories", (None, None, self.n))
        if trajs.shape[1] < 1:
            raise invalid("trajectories", f"needs at least one waypoint, got {trajs.shape}")
        return trajs

    def densify(self, trajectories: np.ndarray) -> np.ndarray:
        """(B, M (k + 1), n) configurations the arm passes through: for each segment (the one
        from ``q_start`` included) ``k = check_substeps`` evenly spaced interior configurations
        of its linear joint interpolation, then its end waypoint."""
        trajs = self._trajectories(trajectories)
        k = int(self.settings.check_substeps)
        if k == 0:
            return trajs
        b, m, n = trajs.shape
        prev = np.concatenate([np.broadcast_to(self.problem.q_start, (b, 1, n)), trajs[:, :-1]],
                              axis=1)
        frac = np.arange(1, k + 2, dtype=np.float64) / (k + 1)                  # (k + 1,)
        dense = prev[:, :, None] + frac[None, None, :, None] * (trajs - prev)[:, :, None]
        return dense.reshape(b, m * (k + 1), n)

    def violations_batch(self, trajectories: np.ndarray,
                         inside_segments: bool = True) -> dict[str, np.ndarray]:
        """:meth:`violations` of B trajectories (B, M, n) at once; values (B,). The cone and
        the table are checked at the waypoints and, with ``inside_segments``, inside the
        segments (:meth:`densify`)."""
        trajs = self._trajectories(trajectories)
        b, m, n = trajs.shape
        if self.kernel is not None and m == self.settings.n_waypoints:
            k = int(self.settings.check_substeps) if inside_segments else 0
            lim, cone, table, goal = self.kernel.violations(trajs.reshape(b, m * n), k)
            return {"limits": lim, "cone": cone, "table": table, "goal": goal}
        if b == 0:  # no trajectories, no violations (as the kernel)
            return {key: np.zeros(0) for key in ("limits", "cone", "table", "goal")}
        lim = np.maximum(np.max(self.kin.lower - trajs, axis=(1, 2)),
                         np.max(trajs - self.kin.upper, axis=(1, 2)))
        dense = self.densify(trajs) if inside_segments else trajs
        flat = dense.reshape(-1, n)
        poses = self.kin.poses_batch(flat)
        cents = np.einsum("mij,j->mi", poses[:, :3, :3], self.centroid_in_gripper) + poses[:, :3, 3]
        cone = (np.asarray(self.problem.cone.signed_distance(cents)).reshape(b, -1)
                + self.settings.cone_margin).max(axis=1)
        table = np.zeros(b)
        if self.sphere_mask.any():
            c, r, _ = self.kin.spheres_batch(flat)
            c = c[:, self.sphere_mask]
            k = c.shape[1]
            need = (r[self.sphere_mask] + self.sphere_threshold[self.sphere_mask])[None]
            sd = np.asarray(self.problem.table.signed_distance(c.reshape(-1, 3))).reshape(-1, k)
            table = np.maximum(table, (need - sd).reshape(b, -1).max(axis=1))
        if len(self.corners_in_gripper):
            corners = (np.einsum("mij,kj->mki", poses[:, :3, :3], self.corners_in_gripper)
                       + poses[:, None, :3, 3])
            k = corners.shape[1]
            sd = np.asarray(self.problem.table.signed_distance(corners.reshape(-1, 3)))
            table = np.maximum(table, (self.corner_threshold[None] - sd.reshape(-1, k))
                               .reshape(b, -1).max(axis=1))
        goal = np.linalg.norm(cents.reshape(b, -1, 3)[:, -1] - self.problem.goal_position_in_world,
                              axis=1)
        return {"limits": np.maximum(lim, 0.0), "cone": np.maximum(cone, 0.0),
                "table": np.maximum(table, 0.0), "goal": goal}

    def feasible_batch(self, trajectories: np.ndarray) -> np.ndarray:
        """(B,) bool: :meth:`check` (with the goal) for B trajectories at once. The segments'
        insides are checked only for the trajectories whose waypoints pass (most CEM samples
        that fail, fail there)."""
        trajs = np.asarray(trajectories, dtype=np.float64)

        def ok(v: dict[str, np.ndarray]) -> np.ndarray:
            return ((v["limits"] <= self.settings.limit_tolerance) & (v["cone"] <= 1e-3)
                    & (v["table"] <= 1e-3) & (v["goal"] <= self.settings.goal_tolerance))

        feasible = ok(self.violations_batch(trajs, inside_segments=False))
        if feasible.any() and self.settings.check_substeps > 0:
            feasible[feasible] = ok(self.violations_batch(trajs[feasible]))
        return feasible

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
        qs, err = self.project_goal_batch(np.asarray(q, dtype=np.float64)[None], iterations)
        return qs[0], float(err[0])

    def project_goal_batch(self, qs: np.ndarray, iterations: int = 8, independent: bool = False
                           ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`project_goal` for B configurations (B, n); returns (B, n) and errors (B,).

        The batch stops when every configuration is within a fifth of the goal tolerance; with
        ``independent`` each configuration stops on its own, as :meth:`project_goal` one at a
        time would (the same numbers, in one batched pass)."""
        qs = np.clip(np.array(qs, dtype=np.float64), self.kin.lower, self.kin.upper)
        goal = self.problem.goal_position_in_world
        eye = np.eye(3)[None]
        rows = np.arange(len(qs))
        for _ in range(iterations):
            poses, jacs = self.kin.frames_batch(qs[rows])
            p = np.einsum("bij,j->bi", poses[:, :3, :3], self.centroid_in_gripper) + poses[:, :3, 3]
            e = goal[None] - p
            near = np.linalg.norm(e, axis=1) < 0.2 * self.settings.goal_tolerance
            if np.all(near):
                break
            if independent:
                rows, poses, jacs, p, e = (a[~near] for a in (rows, poses, jacs, p, e))
            jp = _points_jacobian(jacs, poses[:, :3, 3], p[:, None])[:, 0]     # (B, 3, n)
            x = np.linalg.solve(jp @ jp.transpose(0, 2, 1) + 1e-4 * eye, e[..., None])[..., 0]
            qs[rows] = np.clip(qs[rows] + np.einsum("bkn,bk->bn", jp, x), self.kin.lower,
                               self.kin.upper)
        poses = self.kin.poses_batch(qs)
        p = np.einsum("bij,j->bi", poses[:, :3, :3], self.centroid_in_gripper) + poses[:, :3, 3]
        return qs, np.linalg.norm(goal[None] - p, axis=1)

    # ---------------------------------------------------------------- SQP
    def _kinematics(self, traj: np.ndarray, midpoints: bool = True) -> dict[str, np.ndarray]:
        """Batched kinematics of all waypoints (M, n): poses, Jacobians, centroid Jacobians,
        spheres and object-box corners with their Jacobians; with ``midpoints`` also the
        centroid and its Jacobian at the segment midpoints."""
        poses, jacs = self.kin.frames_batch(traj)
        origins = poses[:, :3, 3]
        cents = np.einsum("mij,j->mi", poses[:, :3, :3], self.centroid_in_gripper) + origins
        out: dict[str, np.ndarray] = {
            "poses": poses, "jacs": jacs, "cents": cents,
            "cjacs": _points_jacobian(jacs, origins, cents[:, None, :])[:, 0],
        }
        if midpoints:
            prev = np.vstack([self.problem.q_start[None], traj[:-1]])
            mposes, mjacs = self.kin.frames_batch(0.5 * (prev + traj))
            mcents = (np.einsum("mij,j->mi", mposes[:, :3, :3], self.centroid_in_gripper)
                      + mposes[:, :3, 3])
            out["mid_cents"] = mcents
            out["mid_cjacs"] = _points_jacobian(mjacs, mposes[:, :3, 3], mcents[:, None, :])[:, 0]
        if self.sphere_mask.any():
            c, r, j = self.kin.spheres_batch(traj)
            out["sph_c"] = c[:, self.sphere_mask]
            out["sph_r"] = r[self.sphere_mask]
            out["sph_j"] = j[:, self.sphere_mask]
        if len(self.corners_in_gripper):
            corners = (np.einsum("mij,kj->mki", poses[:, :3, :3], self.corners_in_gripper)
                       + origins[:, None, :])
            out["corners"] = corners
            out["corner_j"] = _points_jacobian(jacs, origins, corners)
        return out

    def _constraint_values(self, kinem: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
        """(values (m, c), gradients (m, c, n)) of all inequality constraints per waypoint,
        in centimetres: [cone, cone at the midpoint of the segment ending at the waypoint,
        spheres..., corners...]. The midpoint column's gradient is with respect to either end
        of its segment (each end moves the midpoint by half its step); without the midpoints'
        kinematics it holds +inf (satisfied) and a zero gradient."""
        s = self.settings
        vals, grads = [], []
        for key, scale in (("", 1.0), ("mid_", 0.5)):
            if key + "cents" not in kinem:
                vals.append(np.full((len(kinem["cents"]), 1), np.inf))
                grads.append(np.zeros_like(kinem["cjacs"][:, :1, :]))
                continue
            cents, cjacs = kinem[key + "cents"], kinem[key + "cjacs"]
            sd = np.asarray(self.problem.cone.signed_distance(cents), dtype=np.float64)
            gd = np.asarray(self.problem.cone.gradient(cents), dtype=np.float64)
            vals.append((-(sd + s.cone_margin))[:, None])
            grads.append(-scale * np.einsum("mi,min->mn", gd, cjacs)[:, None, :])
        table = self.problem.table
        if "sph_c" in kinem:
            c = kinem["sph_c"]
            m, k, _ = c.shape
            flat = c.reshape(-1, 3)
            sdt = np.asarray(table.signed_distance(flat), dtype=np.float64).reshape(m, k)
            gdt = np.asarray(table.gradient(flat), dtype=np.float64).reshape(m, k, 3)
            vals.append(sdt - kinem["sph_r"][None] - self.sphere_threshold[self.sphere_mask][None])
            grads.append(np.einsum("mki,mkin->mkn", gdt, kinem["sph_j"]))
        if "corners" in kinem:
            c = kinem["corners"]
            m, k, _ = c.shape
            flat = c.reshape(-1, 3)
            sdc = np.asarray(table.signed_distance(flat), dtype=np.float64).reshape(m, k)
            gdc = np.asarray(table.gradient(flat), dtype=np.float64).reshape(m, k, 3)
            vals.append(sdc - self.corner_threshold[None])
            grads.append(np.einsum("mki,mkin->mkn", gdc, kinem["corner_j"]))
        return (np.concatenate(vals, axis=1) / POSITION_SCALE,
                np.concatenate(grads, axis=1) / POSITION_SCALE)

    def constraint_values(self, x: np.ndarray) -> np.ndarray:
        """All inequality values (M, c), centimetres, midpoints included (the active-set
        pruning's view of a trajectory). ``x``: (M n,) or (M, n), finite."""
        xs = self._flat_x(x)
        if self.kernel is not None:
            return self.kernel.constraint_values(xs)
        m, n = self.settings.n_waypoints, self.n
        return self._constraint_values(self._kinematics(xs.reshape(m, n)))[0]

    def _flat_x(self, x: Any) -> np.ndarray:
        """``x`` (M n,) or (M, n) as a finite contiguous (M n,) float64 array, else a
        ValueError naming ``x``."""
        m, n = self.settings.n_waypoints, self.n
        shape = np.shape(x)
        if shape not in ((m * n,), (m, n)):
            raise invalid("x", f"must have shape ({m * n},) or ({m}, {n}), got {shape}")
        return as_array(np.reshape(x, m * n), "x", (m * n,))

    def _rotation_targets(self, goal_rotation: np.ndarray | None,
                          guides: np.ndarray | None) -> np.ndarray | None:
        """(M, 9) rotation targets, row-major: the slerp ``guides`` (M-1, 3, 3) then
        ``goal_rotation`` (3, 3); None without either (no rotation terms)."""
        if goal_rotation is None or guides is None:
            return None
        m = self.settings.n_waypoints
        return np.concatenate([guides, goal_rotation[None]]).reshape(m, 9)

    def _evaluate(self, x: np.ndarray, goal_rotation: np.ndarray | None,
                  guide_rotations: np.ndarray | None, active: np.ndarray,
                  rot_targets: np.ndarray | None = None) -> dict[str, Any]:
        """Cost, gradient, constraints and their Jacobians at x (memoised for the last x,
        active set and rotation targets). ``rot_targets`` (M, 9): the guides then the goal
        rotation (:meth:`_rotation_targets`), if already stacked."""
        if rot_targets is None:
            rot_targets = self._rotation_targets(goal_rotation, guide_rotations)
        key = (x.tobytes(), active.shape, active.tobytes(),
               None if rot_targets is None else rot_targets.tobytes())
        if key == self._last_key:
            return self._last
        if self.kernel is None:
            self._last = self._evaluate_numpy(x, rot_targets, active)
        else:
            out = self.kernel.evaluate(np.ascontiguousarray(x, dtype=np.float64), rot_targets,
                                       np.ascontiguousarray(active, dtype=bool))
            self._last = dict(zip(("cost", "grad", "ineq", "ineq_jac", "eq", "eq_jac",
                                   "all_ineq", "hdiag"), out, strict=True))
        self._last_key = key
        return self._last

    def _evaluate_numpy(self, x: np.ndarray, rot_targets: np.ndarray | None,
                        active: np.ndarray) -> dict[str, Any]:
        """:meth:`_evaluate` in numpy (the reference of the Rust kernel); ``rot_targets``
        (M, 9) or None."""
        s = self.settings
        m, n = s.n_waypoints, self.n
        traj = x.reshape(m, n)
        inv2 = 1.0 / POSITION_SCALE**2
        goal = self.problem.goal_position_in_world
        p0 = self.start_centroid
        kinem = self._kinematics(traj, midpoints=bool(active[:, 1].any()))
        cents, cjacs = kinem["cents"], kinem["cjacs"]
        frac = np.arange(1, m + 1, dtype=np.float64)[:, None] / m
        targets = p0[None] + frac * (goal - p0)[None]
        weights = np.ones(m)
        weights[-1] = s.p_t
        res = cents - targets
        cost = float(inv2 * np.sum(weights * np.sum(res * res, axis=1)))
        grad = 2.0 * inv2 * weights[:, None] * np.einsum("min,mi->mn", cjacs, res)
        hdiag = 2.0 * inv2 * weights[:, None] * np.sum(cjacs * cjacs, axis=1)
        hdiag += 4.0 * s.w_smooth
        if rot_targets is not None:
            rts = rot_targets.reshape(m, 3, 3)
            wr = np.full(m, s.w_path_rotation)
            wr[-1] = s.w_goal_rotation
            rot = kinem["poses"][:, :3, :3]
            jang = kinem["jacs"][:, 3:]
            cost += float(np.sum(wr * np.sum((rot - rts) ** 2, axis=(1, 2))))
            axis = cross3(rot.transpose(0, 2, 1), rts.transpose(0, 2, 1)).sum(axis=1)
            grad -= 2.0 * wr[:, None] * np.einsum("mkn,mk->mn", jang, axis)
            hdiag += 4.0 * wr[:, None] * np.sum(jang * jang, axis=1)
        if s.w_smooth > 0:
            prev = np.vstack([self.problem.q_start[None], traj[:-1]])
            d = traj - prev
            cost += s.w_smooth * float(np.sum(d * d))
            grad += 2.0 * s.w_smooth * d
            grad[:-1] -= 2.0 * s.w_smooth * d[1:]
        vals, grads = self._constraint_values(kinem)
        wj, cj = np.nonzero(active)
        ineq_jac = np.zeros((len(wj), m, n))
        ineq_jac[np.arange(len(wj)), wj] = grads[wj, cj]
        mid = np.nonzero((cj == 1) & (wj > 0))[0]      # a midpoint also moves with its start
        ineq_jac[mid, wj[mid] - 1] = grads[wj[mid], 1]
        eq_jac = np.zeros((3, m, n))
        eq_jac[:, -1, :] = cjacs[-1] / POSITION_SCALE
        return {
            "cost": cost,
            "grad": grad.ravel(),
            "ineq": vals[wj, cj],
            "ineq_jac": ineq_jac.reshape(len(wj), m * n),
            "eq": (cents[-1] - goal) / POSITION_SCALE,
            "eq_jac": eq_jac.reshape(3, m * n),
            "all_ineq": vals,
            "hdiag": hdiag.ravel(),
        }

    def guide_rotations(self, goal_rotation: np.ndarray) -> np.ndarray:
        """(M-1, 3, 3) slerp from the start gripper orientation towards ``goal_rotation``."""
        m = self.settings.n_waypoints
        key = Rotation.from_matrix(np.stack([self.start_pose[:3, :3], goal_rotation]))
        times = np.arange(1, m, dtype=np.float64) / m
        return Slerp([0.0, 1.0], key)(times).as_matrix().reshape(-1, 3, 3)

    def guide_rotations_batch(self, goal_rotations: np.ndarray) -> np.ndarray:
        """(B, M-1, 3, 3) :meth:`guide_rotations` of B goal orientations (B, 3, 3) at once:
        scipy's Slerp arithmetic (``r0 * exp(t log(r0^-1 r1))``) on the whole batch."""
        m = self.settings.n_waypoints
        goals = np.asarray(goal_rotations, dtype=np.float64).reshape(-1, 3, 3)
        b = len(goals)
        keys = Rotation.from_matrix(np.concatenate([self.start_pose[:3, :3][None], goals]))
        start, ends = keys[0], keys[1:]
        rotvecs = (start.inv() * ends).as_rotvec()                       # (B, 3)
        times = np.arange(1, m, dtype=np.float64) / m
        steps = Rotation.from_rotvec((rotvecs[:, None, :] * times[None, :, None]).reshape(-1, 3))
        return (start * steps).as_matrix().reshape(b, m - 1, 3, 3)

    def initial_guess(self, goal_rotation: np.ndarray | None) -> np.ndarray:
        """(M, n) joint interpolation from q_start to an IK solution of the goal pose."""
        return self.initial_guesses(None if goal_rotation is None else goal_rotation[None])[0]

    def initial_guesses(self, goal_rotations: np.ndarray | None) -> np.ndarray:
        """(B, M, n) initial trajectories for B goal orientations (B, 3, 3) (batched IK,
        then the goal position is enforced by :meth:`project_goal`). ``None``: one guess
        keeping the start orientation."""
        rots = (self.start_pose[:3, :3][None] if goal_rotations is None
                else np.asarray(goal_rotations, dtype=np.float64).reshape(-1, 3, 3))
        targets = np.stack([self.goal_pose_for(r) for r in rots])
        qs, _ = self.kin.ik_batch(targets, self.problem.q_start)
        qs, _ = self.project_goal_batch(qs, independent=True)
        return np.stack([interpolate_joints(self.problem.q_start, q, self.settings.n_waypoints)
                         for q in qs])

    def solve(self, goal_rotation: np.ndarray | None = None,
              initial: np.ndarray | None = None,
              guides: np.ndarray | None = None) -> TransitionSolution:
        """Solve Eq. 13-16 by SLSQP.

        Parameters
        ----------
        goal_rotation : (3, 3) float64 or None
            Orientation of the surrogate goal for the gripper (Alg. 2 line 3); ``None`` means
            no orientation terms (goal-directed baseline).
        initial : (M, n) float64 or None
            Initial trajectory; default :meth:`initial_guess`.
        guides : (M-1, 3, 3) float64 or None
            :meth:`guide_rotations` of ``goal_rotation`` if already computed (the seeds get
            them in one batch).
        """
        s = self.settings
        m, n = s.n_waypoints, self.n
        if goal_rotation is not None:
            goal_rotation = as_array(goal_rotation, "goal_rotation", (3, 3))
        if guides is not None:
            guides = as_array(guides, "guides", (m - 1, 3, 3))
        elif goal_rotation is not None:
            guides = self.guide_rotations(goal_rotation)
        rts = self._rotation_targets(goal_rotation, guides)
        x0 = (self.initial_guess(goal_rotation) if initial is None
              else np.asarray(initial, dtype=np.float64)).reshape(m * n)
        x0 = np.clip(x0, np.tile(self.kin.lower, m), np.tile(self.kin.upper, m))

        # Active-set pruning: a table constraint (one sphere or box corner, at all waypoints)
        # enters the QP once it comes within activation_distance anywhere along the current
        # trajectory; if a solve violates a left-out constraint, the close ones are added and
        # SLSQP restarts from the result (at most ``max_rounds`` solves). The cone at the
        # waypoints is always in; at the segment midpoints it is handled like the table (in
        # from the start where it comes close, else added once a solve violates it).
        thr = s.activation_distance / POSITION_SCALE
        vals0 = self.constraint_values(x0)
        active = np.broadcast_to((vals0 < thr).any(axis=0), vals0.shape).copy()
        active[:, 0] = True
        x = x0
        res: Any = None
        nit = 0
        for _ in range(s.max_rounds):
            self._last_key = None

            def ev(y: np.ndarray, active: np.ndarray = active) -> dict[str, Any]:
                return self._evaluate(np.asarray(y, dtype=np.float64), goal_rotation, guides,
                                      active, rts)

            x, res = solve_slsqp(ev, x, np.tile(self.kin.lower, m), np.tile(self.kin.upper, m),
                                 s.maxiter, s.ftol)
            nit += int(res.get("nit", 0))
            vals = self.constraint_values(x)
            violated = (vals < -1e-3 / POSITION_SCALE).any(axis=0) & ~active[0]
            if not violated.any():
                break
            active[:, violated | ((vals < thr).any(axis=0))] = True
        traj = x.reshape(m, n)
        ok, reason = self.check(traj)
        cost = float(ev(traj.ravel())["cost"])
        goal_err = float(np.linalg.norm(self.centroid(traj[-1])
                                        - self.problem.goal_position_in_world))
        if not ok:
            reason = f"SLSQP ({res.message}): {reason}"
        return TransitionSolution(ok, reason, traj, cost, goal_err, nit)
