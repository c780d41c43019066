"""Batched forward kinematics for the planners, identified from the ``BaxterKinematics`` API.

The SQPs and the CEM evaluate thousands of configurations; one Python call per configuration
(and per collision sphere Jacobian) dominates their run time. A serial chain of revolute
joints is fully described by its joint screws at one reference configuration q_ref (product of
exponentials, Lynch & Park ch. 4)::

    T(q) = exp([S_1] dq_1) ... exp([S_n] dq_n) T(q_ref),   dq = q - q_ref

The screws come from the interface itself: column i of ``kin.jacobian(q_ref)`` is
``[w_i x (p - o_i); w_i]`` for the gripper origin p, so w_i and a point o_i on axis i follow
(``o_i = p - v_i x w_i``). A point rigidly attached to the link after joint k (a collision
sphere centre, a jaw tip) moves with the first k exponentials; k is read off the zero columns
of the sphere Jacobians at q_ref. :class:`PoeModel` checks itself against the interface at
random configurations and is only used when it matches to 1e-6 m; otherwise
:class:`~recon.planning.base.KinCache` calls the interface directly.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["PoeModel", "rodrigues"]


def _skew_and_square(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return k, k @ k


def rodrigues(axis: np.ndarray, angles: np.ndarray,
              skew: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(B, 3, 3) rotations by ``angles`` (B,) about the unit ``axis`` (3,); ``skew`` = the
    axis's ``([K], [K]^2)`` if already computed."""
    k, kk = _skew_and_square(axis) if skew is None else skew
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return _EYE3 + s * k[None] + (1.0 - c) * kk[None]


_EYE3 = np.eye(3)[None]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


class PoeModel:
    """Product-of-exponentials model of the arm identified from ``kin`` at ``q_ref``.

    Parameters
    ----------
    kin : BaxterKinematics-like
    q_ref : (n,) float64 or None
        Reference configuration (default: mid-range of the joint limits).

    Raises
    ------
    ValueError
        If the Jacobian's angular columns are not unit vectors (not a revolute chain).
    """

    def __init__(self, kin: Any, q_ref: np.ndarray | None = None) -> None:
        lower = np.asarray(kin.lower, dtype=np.float64)
        upper = np.asarray(kin.upper, dtype=np.float64)
        self.n = len(lower)
        self.q_ref = (0.5 * (lower + upper) if q_ref is None
                      else np.asarray(q_ref, dtype=np.float64))
        pose = np.asarray(kin.gripper_pose(self.q_ref), dtype=np.float64)
        jac = np.asarray(kin.jacobian(self.q_ref), dtype=np.float64)
        w = jac[3:].T.copy()
        if not np.allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-6):
            raise ValueError("kin.jacobian's angular columns are not unit axes (not revolute)")
        self.axes = w
        self._skews = [_skew_and_square(a) for a in w]
        self.points = pose[:3, 3][None] - _cross(jac[:3].T, w)
        self.gripper_ref = pose
        tips = np.asarray(kin.jaw_tips(self.q_ref), dtype=np.float64) if hasattr(
            kin, "jaw_tips") else pose[:3, 3][None]
        mid = tips.mean(axis=0)
        self.tip_mid_in_gripper = np.linalg.inv(pose)[:3, :3] @ mid + np.linalg.inv(pose)[:3, 3]
        c, r, j = kin.collision_spheres(self.q_ref)
        self.sphere_ref = np.asarray(c, dtype=np.float64).reshape(-1, 3)
        self.sphere_radii = np.asarray(r, dtype=np.float64).reshape(-1)
        jj = np.asarray(j, dtype=np.float64).reshape(-1, 3, self.n)
        moving = np.abs(jj).max(axis=1) > 1e-12  # (s, n)
        self._memo_key: bytes | None = None
        self._memo: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
        self.sphere_count = np.array([int(np.nonzero(m)[0].max()) + 1 if m.any() else 0
                                      for m in moving], dtype=np.int64)

    # ------------------------------------------------------------------ core
    def _chain(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotations (B, n+1, 3, 3) and translations (B, n+1, 3) of G_0 = I .. G_n.

        The last call is memoised (frames and spheres of the same batch share one chain)."""
        qs = np.ascontiguousarray(qs, dtype=np.float64).reshape(-1, self.n)
        key = qs.tobytes()
        if key == self._memo_key:
            return self._memo
        b = len(qs)
        rot = np.empty((b, self.n + 1, 3, 3))
        tr = np.empty((b, self.n + 1, 3))
        rot[:, 0] = np.eye(3)
        tr[:, 0] = 0.0
        dq = qs - self.q_ref[None]
        for i in range(self.n):
            ri = rodrigues(self.axes[i], dq[:, i], self._skews[i])  # (B, 3, 3)
            ti = self.points[i][None] - ri @ self.points[i]        # (B, 3)
            rot[:, i + 1] = rot[:, i] @ ri
            tr[:, i + 1] = np.einsum("bij,bj->bi", rot[:, i], ti) + tr[:, i]
        self._memo_key, self._memo = key, (rot, tr)
        return rot, tr

    def _current_axes(self, rot: np.ndarray, tr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World axes (B, n, 3) and axis points (B, n, 3) of every joint."""
        w = np.einsum("bnij,nj->bni", rot[:, :-1], self.axes)
        o = np.einsum("bnij,nj->bni", rot[:, :-1], self.points) + tr[:, :-1]
        return w, o

    def poses(self, qs: np.ndarray) -> np.ndarray:
        """(B, 4, 4) world_from_gripper for configurations (B, n)."""
        rot, tr = self._chain(qs)
        out = np.zeros((len(rot), 4, 4))
        out[:, :3, :3] = rot[:, -1] @ self.gripper_ref[:3, :3]
        out[:, :3, 3] = rot[:, -1] @ self.gripper_ref[:3, 3] + tr[:, -1]
        out[:, 3, 3] = 1.0
        return out

    def frames(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses (B, 4, 4) and gripper Jacobians (B, 6, n) [linear; angular]."""
        rot, tr = self._chain(qs)
        poses = np.zeros((len(rot), 4, 4))
        poses[:, :3, :3] = rot[:, -1] @ self.gripper_ref[:3, :3]
        poses[:, :3, 3] = rot[:, -1] @ self.gripper_ref[:3, 3] + tr[:, -1]
        poses[:, 3, 3] = 1.0
        w, o = self._current_axes(rot, tr)
        lin = _cross(w, poses[:, None, :3, 3] - o)                 # (B, n, 3)
        jac = np.concatenate([lin.transpose(0, 2, 1), w.transpose(0, 2, 1)], axis=1)
        return poses, jac

    def spheres(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (B, s, 3), radii (s,), Jacobians (B, s, 3, n)."""
        rot, tr = self._chain(qs)
        k = self.sphere_count
        rk, tk = rot[:, k], tr[:, k]                               # (B, s, 3, 3), (B, s, 3)
        centres = np.einsum("bsij,sj->bsi", rk, self.sphere_ref) + tk
        w, o = self._current_axes(rot, tr)
        cols = _cross(w[:, None], centres[:, :, None] - o[:, None])  # (B, s, n, 3)
        mask = (np.arange(self.n)[None] < k[:, None]).astype(np.float64)  # (s, n)
        jac = (cols * mask[None, :, :, None]).transpose(0, 1, 3, 2)
        return centres, self.sphere_radii.copy(), jac

    # ------------------------------------------------------------------ validation
    def max_error(self, kin: Any, qs: np.ndarray) -> float:
        """Largest deviation (metres / unitless) from the interface at configurations (B, n)."""
        poses, jacs = self.frames(qs)
        cs, _, js = self.spheres(qs)
        err = 0.0
        for b, q in enumerate(np.asarray(qs, dtype=np.float64)):
            err = max(err, float(np.abs(poses[b] - np.asarray(kin.gripper_pose(q))).max()))
            err = max(err, float(np.abs(jacs[b] - np.asarray(kin.jacobian(q))).max()))
            c, _, j = kin.collision_spheres(q)
            if len(cs[b]):
                err = max(err, float(np.abs(cs[b] - np.asarray(c)).max()))
                err = max(err, float(np.abs(js[b] - np.asarray(j)).max()))
        return err
