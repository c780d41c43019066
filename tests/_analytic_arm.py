"""Analytic 7-joint serial arm implementing the BaxterKinematics interface (product of
exponentials), plus analytic table/cone stand-ins. Used to test the planners' SQP and CEM
machinery against closed-form kinematics (gradients, limits, goal reaching)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


_EYE4 = np.eye(4)
_EYE3 = np.eye(3)


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _cross(a, b):
    """np.cross for (..., 3) arrays without numpy's axis handling overhead."""
    a, b = np.asarray(a), np.asarray(b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _exp(w, p, theta):
    """Rigid transform of a rotation by theta about the axis (w, through p)."""
    k = _skew(w)
    r = _EYE3 + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)  # Rodrigues
    t = _EYE4.copy()
    t[:3, :3] = r
    t[:3, 3] = p - r @ p
    return t


class AnalyticArm:
    """7-DOF arm, shoulder at (0, 0, 0.3), extended along +x at q = 0."""

    joint_names = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")

    def __init__(self, base=(0.0, 0.0, 0.3)):
        b = np.asarray(base, dtype=float)
        ex, ey, ez = np.eye(3)
        self.axes = np.array([ez, ey, ex, ey, ex, ey, ex])
        self.points = b + np.array([[0, 0, 0], [0, 0, 0], [0.1, 0, 0], [0.4, 0, 0],
                                    [0.5, 0, 0], [0.75, 0, 0], [0.8, 0, 0]], dtype=float)
        self.tool = np.eye(4)
        self.tool[:3, :3] = np.column_stack([ey, ez, ex])  # x = closing, z = approach (+x)
        self.tool[:3, 3] = b + [0.95, 0, 0]
        # spheres: (link index the sphere moves with, zero-config centre, radius)
        self.spheres = [(-1, b, 0.08), (2, b + [0.25, 0, 0], 0.05), (3, b + [0.4, 0, 0], 0.05),
                        (5, b + [0.65, 0, 0], 0.04)]
        self.lower = np.array([-1.7, -2.1, -3.0, -0.05, -3.0, -1.5, -3.05])
        self.upper = np.array([1.7, 1.0, 3.0, 2.6, 3.0, 2.0, 3.05])
        self.q_home = np.array([0.0, -0.3, 0.0, 0.8, 0.0, 1.0, 0.0])
        self.jaw_half_width = 0.03

    def _chain(self, q):
        q = np.asarray(q, dtype=float)
        key = q.tobytes()
        if getattr(self, "_memo_key", None) == key:
            return self._memo
        ts = [np.eye(4)]
        for w, p, th in zip(self.axes, self.points, q, strict=True):
            ts.append(ts[-1] @ _exp(w, p, th))
        self._memo_key, self._memo = key, ts
        return ts  # ts[i] = product of the first i exponentials

    def _axes_points(self, ts):
        ws = np.array([ts[i][:3, :3] @ self.axes[i] for i in range(7)])
        ps = np.array([ts[i][:3, :3] @ self.points[i] + ts[i][:3, 3] for i in range(7)])
        return ws, ps

    def gripper_pose(self, q):
        return self._chain(q)[-1] @ self.tool

    def jacobian(self, q):
        ts = self._chain(q)
        ws, ps = self._axes_points(ts)
        p = (ts[-1] @ self.tool)[:3, 3]
        return np.vstack([_cross(ws, p - ps).T, ws.T])

    def jaw_tips(self, q):
        t = self.gripper_pose(q)
        d = self.jaw_half_width * t[:3, 0]
        return np.array([t[:3, 3] + d, t[:3, 3] - d])

    def jaw_tip_jacobians(self, q):
        t, j = self.gripper_pose(q), self.jacobian(q)
        out = []
        for tip in self.jaw_tips(q):
            out.append(j[:3] - _skew(tip - t[:3, 3]) @ j[3:])
        return np.array(out)

    def collision_spheres(self, q):
        ts = self._chain(q)
        ws, ps = self._axes_points(ts)
        cs, rs, js = [], [], []
        for link, c0, r in self.spheres:
            t = ts[link + 1]
            c = t[:3, :3] @ c0 + t[:3, 3]
            jac = np.zeros((3, 7))
            for i in range(link + 1):
                jac[:, i] = _cross(ws[i], c - ps[i])
            cs.append(c)
            rs.append(r)
            js.append(jac)
        return np.array(cs), np.array(rs), np.array(js)

    def ik(self, world_from_gripper_target, q_seed=None):
        target = np.asarray(world_from_gripper_target, dtype=float)
        q = np.array(self.q_home if q_seed is None else q_seed, dtype=float)
        for _ in range(300):
            t = self.gripper_pose(q)
            e_p = target[:3, 3] - t[:3, 3]
            e_r = Rotation.from_matrix(target[:3, :3] @ t[:3, :3].T).as_rotvec()
            e = np.concatenate([e_p, 0.3 * e_r])
            if np.linalg.norm(e) < 1e-6:
                break
            j = self.jacobian(q)
            j[3:] *= 0.3
            dq = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), e)
            q = np.clip(q + np.clip(dq, -0.3, 0.3), self.lower, self.upper)
        return q, float(np.linalg.norm(target[:3, 3] - self.gripper_pose(q)[:3, 3]))

    def gripper_mesh(self):
        import trimesh

        return trimesh.creation.box(extents=(0.09, 0.03, 0.08),
                                    transform=np.array([[1, 0, 0, 0], [0, 1, 0, 0],
                                                        [0, 0, 1, -0.06], [0, 0, 0, 1.0]]))


class HalfSpaceTable:
    """Table top z <= height as a signed-distance half space (outside > 0)."""

    def __init__(self, height=0.0):
        self.height = height

    def signed_distance(self, points):
        return np.asarray(points, dtype=float).reshape(-1, 3)[:, 2] - self.height

    def gradient(self, points):
        n = np.asarray(points).reshape(-1, 3).shape[0]
        return np.tile([0.0, 0.0, 1.0], (n, 1))


class BallRegion:
    """A ball standing in for the view cone: signed distance |p - c| - r (< 0 inside)."""

    def __init__(self, centre, radius):
        self.centre, self.radius = np.asarray(centre, dtype=float), float(radius)

    def signed_distance(self, points):
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        return np.linalg.norm(p - self.centre, axis=1) - self.radius

    def gradient(self, points):
        d = np.asarray(points, dtype=float).reshape(-1, 3) - self.centre
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
