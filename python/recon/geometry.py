"""Signed-distance models of the camera's viewable region (truncated cone) and the table (box).

Both return signed distances in metres, negative inside, and their gradients with respect to
the query points (unit vectors almost everywhere), as needed by the planner's cone constraint
``C_cone`` (Section IV-D) and the table collision constraint.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["TableBox", "ViewCone"]


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim == 1 and points.shape == (3,):
        points = points[None]
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points contains NaN or inf")
    return points


@dataclass(frozen=True)
class TableBox:
    """Axis-aligned box approximating the table (world frame).

    Attributes
    ----------
    centre : (3,) float64, metres
    half_extents : (3,) float64, metres
    """

    centre: np.ndarray
    half_extents: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.centre, dtype=np.float64).reshape(-1)
        h = np.asarray(self.half_extents, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or h.shape != (3,):
            raise ValueError("centre and half_extents must have shape (3,)")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(h)) and np.all(h > 0)):
            raise ValueError("centre must be finite and half_extents finite and positive")
        object.__setattr__(self, "centre", c)
        object.__setattr__(self, "half_extents", h)

    @property
    def top_z(self) -> float:
        """Height of the table top (m)."""
        return float(self.centre[2] + self.half_extents[2])

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance (n,) in metres of points (n, 3), negative inside."""
        d = np.abs(_check_points(points) - self.centre) - self.half_extents
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
        inside = np.minimum(d.max(axis=1), 0.0)
        return outside + inside

    def gradient(self, points: np.ndarray) -> np.ndarray:
        """Gradient (n, 3) of :meth:`signed_distance` (unit length except on the medial axis)."""
        points = _check_points(points)
        rel = points - self.centre
        sign = np.where(rel >= 0, 1.0, -1.0)
        d = np.abs(rel) - self.half_extents
        out = np.maximum(d, 0.0)
        norm = np.linalg.norm(out, axis=1)
        grad = np.zeros_like(points)
        outside = norm > 0
        grad[outside] = sign[outside] * out[outside] / norm[outside, None]
        ins = np.nonzero(~outside)[0]
        k = np.argmax(d[ins], axis=1)
        grad[ins, k] = sign[ins, k]
        return grad


@dataclass(frozen=True)
class ViewCone:
    """Truncated circular cone: the region the camera sees (apex at the camera centre).

    Points ``x`` with camera-frame coordinates ``(r, z)`` (``r`` = distance from the optical
    axis) are inside when ``near <= z <= far`` and ``r <= z tan(half_angle)``. The signed
    distance is exact (distance to the boundary of the solid, negative inside).

    Attributes
    ----------
    world_from_camera : (4, 4) float64 (OpenCV camera frame, z = optical axis)
    half_angle : float, radians
    near, far : float, metres along the optical axis
    """

    world_from_camera: np.ndarray
    half_angle: float
    near: float
    far: float
    _camera_from_world: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pose = np.asarray(self.world_from_camera, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError("world_from_camera must be a finite (4, 4) matrix")
        if not 0 < self.half_angle < np.pi / 2:
            raise ValueError(f"half_angle must be in (0, pi/2), got {self.half_angle}")
        if not 0 <= self.near < self.far:
            raise ValueError(f"need 0 <= near < far, got {self.near}, {self.far}")
        object.__setattr__(self, "world_from_camera", pose)
        object.__setattr__(self, "_camera_from_world", np.linalg.inv(pose))

    @property
    def apex(self) -> np.ndarray:
        """Camera centre (3,) in the world frame."""
        return self.world_from_camera[:3, 3].copy()

    @property
    def axis(self) -> np.ndarray:
        """Optical axis (3,) unit vector in the world frame."""
        return self.world_from_camera[:3, 2].copy()

    def _profile(self):
        t = np.tan(self.half_angle)
        verts = np.array(
            [
                [0.0, self.near],
                [self.near * t, self.near],
                [self.far * t, self.far],
                [0.0, self.far],
            ]
        )
        return verts

    def _closest(self, points: np.ndarray):
        local = points @ self._camera_from_world[:3, :3].T + self._camera_from_world[:3, 3]
        r = np.linalg.norm(local[:, :2], axis=1)
        q = np.stack([r, local[:, 2]], axis=1)
        verts = self._profile()
        best_d = np.full(len(q), np.inf)
        best_c = np.zeros_like(q)
        for a, b in ((verts[0], verts[1]), (verts[1], verts[2]), (verts[2], verts[3])):
            ab = b - a
            t = np.clip(((q - a) @ ab) / (ab @ ab), 0.0, 1.0)
            c = a + t[:, None] * ab
            d = np.linalg.norm(q - c, axis=1)
            better = d < best_d
            best_d[better] = d[better]
            best_c[better] = c[better]
        tan = np.tan(self.half_angle)
        inside = (q[:, 1] >= self.near) & (q[:, 1] <= self.far) & (q[:, 0] <= q[:, 1] * tan)
        return local, r, q, best_c, best_d, inside

    def signed_distance(self, points_in_world: np.ndarray) -> np.ndarray:
        """Signed distance (n,) in metres of world points (n, 3); negative inside."""
        _, _, _, _, d, inside = self._closest(_check_points(points_in_world))
        return np.where(inside, -d, d)

    def contains(self, points_in_world: np.ndarray) -> np.ndarray:
        """(n,) bool, True inside the truncated cone."""
        return self.signed_distance(points_in_world) <= 0

    def gradient(self, points_in_world: np.ndarray) -> np.ndarray:
        """Gradient (n, 3) of :meth:`signed_distance` in world coordinates."""
        local, r, q, c, d, inside = self._closest(_check_points(points_in_world))
        diff = q - c
        norm = np.linalg.norm(diff, axis=1)
        g2 = np.zeros_like(q)
        ok = norm > 1e-12
        g2[ok] = diff[ok] / norm[ok, None]
        # on the boundary itself: outward normal of the active edge
        if np.any(~ok):
            tan = np.tan(self.half_angle)
            slant = np.array([1.0, -tan]) / np.hypot(1.0, tan)
            for i in np.nonzero(~ok)[0]:
                if abs(q[i, 1] - self.near) < 1e-9:
                    g2[i] = (0.0, -1.0)
                elif abs(q[i, 1] - self.far) < 1e-9:
                    g2[i] = (0.0, 1.0)
                else:
                    g2[i] = slant
        g2[inside] *= -1.0
        radial = np.zeros((len(q), 3))
        has_r = r > 1e-12
        radial[has_r, :2] = local[has_r, :2] / r[has_r, None]
        radial[~has_r, 0] = 1.0
        grad_local = g2[:, :1] * radial
        grad_local[:, 2] += g2[:, 1]
        return grad_local @ self.world_from_camera[:3, :3].T
