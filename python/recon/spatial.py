"""Small geometry helpers used across the package, each defined once (numpy only).

Transforms are named ``a_from_b`` (a 4x4 matrix mapping points in frame b to frame a); points
carry their frame in their name. Cameras follow OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from recon.validation import as_array, as_points, invalid

__all__ = [
    "backproject",
    "cross3",
    "damped_least_squares",
    "intrinsics_tuple",
    "rotation_from_vector",
    "rotation_vector",
    "skew",
    "transform_points",
    "voxel_downsample",
]


def transform_points(target_from_source: np.ndarray, points_in_source: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (n, 3) points; returns (n, 3) float64."""
    t = np.asarray(target_from_source, dtype=np.float64)
    if t.shape != (4, 4):
        raise invalid("target_from_source", f"must have shape (4, 4), got {t.shape}")
    p = np.asarray(points_in_source, dtype=np.float64).reshape(-1, 3)
    return p @ t[:3, :3].T + t[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices: (..., 3) -> (..., 3, 3) with ``skew(v) @ w == cross(v, w)``."""
    v = np.asarray(v, dtype=np.float64)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def rotation_from_vector(omega: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``omega`` (3,) (axis times angle, radians): the
    exponential map of SO(3), by Rodrigues' formula."""
    w = as_array(omega, "omega", (3,))
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.asarray(np.eye(3) + skew(w))  # first order; exact to rounding at this size
    k = skew(w / theta)
    return np.asarray(np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k))


def rotation_vector(rot: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (axis times angle in [0, pi]) of a (3, 3) rotation: the logarithm
    of SO(3), the inverse of :func:`rotation_from_vector`, stable near 0 and near pi."""
    r = as_array(rot, "rot", (3, 3))
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0  # sin * k
    angle = float(np.arctan2(np.linalg.norm(w), cos))  # precise near 0 and pi, unlike arccos
    if angle < 1e-6:
        return np.asarray(w)  # sin(angle) ~ angle
    if np.pi - angle > 1e-3:
        return np.asarray(w * (angle / np.sin(angle)))
    # near pi the antisymmetric part vanishes: the axis from the symmetric part,
    # (R + R^T) / 2 = cos(angle) I + (1 - cos(angle)) k k^T, its largest column, signed by w
    kkt = ((r + r.T) / 2.0 - cos * np.eye(3)) / (1.0 - cos)
    col = int(np.argmax(np.diag(kkt)))
    axis = kkt[:, col] / np.linalg.norm(kkt[:, col])
    if axis @ w < 0:
        axis = -axis
    return np.asarray(axis * angle)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Broadcast cross product over the last axis (3); faster than ``np.cross`` on small stacks."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def intrinsics_tuple(intrinsics: Any,
                     name: str = "intrinsics") -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels from an object with those attributes, a 4-sequence or a
    (3, 3) matrix K."""
    if all(hasattr(intrinsics, a) for a in ("fx", "fy", "cx", "cy")):
        values = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    elif np.shape(intrinsics) == (4,):
        values = tuple(np.asarray(intrinsics, dtype=np.float64))
    else:
        k = np.asarray(intrinsics, dtype=np.float64)
        if k.shape != (3, 3):
            raise invalid(name, "must have attributes fx, fy, cx, cy or be a (3, 3) matrix, "
                          f"got {type(intrinsics).__name__} {getattr(k, 'shape', '')}")
        values = (k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    fx, fy, cx, cy = (float(v) for v in values)
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise invalid(name, "focal lengths must be positive and finite")
    return fx, fy, cx, cy


def backproject(
    depth: np.ndarray,
    intrinsics: Any,
    mask: np.ndarray | None = None,
    max_depth: float = np.inf,
) -> np.ndarray:
    """Back-project a depth image to points in the camera frame (OpenCV pinhole model).

    Parameters
    ----------
    depth : (H, W) float, metres along the optical axis; 0, NaN or inf mark invalid pixels
    intrinsics : object with fx, fy, cx, cy (pixels) or (3, 3) matrix K
    mask : (H, W) bool, optional
        Pixels to keep (e.g. the object's pixels); invalid depth is always dropped.
    max_depth : float
        Depths beyond this are dropped, metres.

    Returns
    -------
    points_in_camera : (n, 3) float64, metres, in row-major pixel order
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise invalid("depth", f"must be a non-empty (H, W) array, got shape {d.shape}")
    fx, fy, cx, cy = intrinsics_tuple(intrinsics)
    valid = np.isfinite(d) & (d > 0) & (d <= max_depth)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != d.shape:
            raise invalid("mask", f"must have the depth's shape {d.shape}, got {m.shape}")
        valid &= m.astype(bool)
    v, u = np.nonzero(valid)
    z = d[v, u]
    return np.column_stack([(u - cx) * z / fx, (v - cy) * z / fy, z])


def _unique_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(keys, axis=0, return_inverse=True, return_counts=True)`` of (n, 3) int64
    keys, the inverse flattened: the same sorted rows, inverse and counts, ~10x faster by
    sorting one combined int64 key (the rows' lexicographic order) where it cannot overflow."""
    lo = keys.min(axis=0)
    span = keys.max(axis=0) - lo + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62:
        flat = ((keys[:, 0] - lo[0]) * span[1] + (keys[:, 1] - lo[1])) * span[2] + (keys[:, 2]
                                                                                   - lo[2])
        first, inverse, counts = np.unique(flat, return_index=True, return_inverse=True,
                                           return_counts=True)[1:]
        return keys[first], inverse.reshape(-1), counts
    rows, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return rows, inverse.reshape(-1), counts


def voxel_downsample(
    points: np.ndarray, voxel_size: float, *attributes: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Replace the points of each occupied voxel by their mean.

    Parameters
    ----------
    points : (n, 3) float, metres
    voxel_size : float, metres (> 0)
    *attributes : (n, ...) arrays averaged the same way (e.g. view directions)

    Returns
    -------
    (points_down (m, 3), *attributes_down) ; m = number of occupied voxels, in the order of
    their sorted integer voxel keys
    """
    p = as_points(points, "points")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise invalid("voxel_size", f"must be positive, got {voxel_size}")
    for i, a in enumerate(attributes):
        if len(a) != len(p):
            raise invalid(f"attributes[{i}]", f"has {len(a)} rows, points have {len(p)}")
    if len(p) == 0:
        return (p, *(np.asarray(a, dtype=np.float64) for a in attributes))
    keys = np.floor(p / voxel_size).astype(np.int64)
    _, inverse, counts = _unique_rows(keys)
    out = []
    for arr in (p, *attributes):
        a = np.asarray(arr, dtype=np.float64)
        flat = a.reshape(len(a), -1)
        sums = np.zeros((len(counts), flat.shape[1]))
        np.add.at(sums, inverse, flat)
        out.append((sums / counts[:, None]).reshape((len(counts), *a.shape[1:])))
    return tuple(out)


def damped_least_squares(jacobian: np.ndarray, error: np.ndarray, damping: float) -> np.ndarray:
    """The damped least-squares step ``J^T (J J^T + damping I)^-1 e`` (batched).

    Parameters
    ----------
    jacobian : (..., m, n) float64
    error : (..., m) float64
    damping : float, the Levenberg-Marquardt term (squared units of ``error``)

    Returns
    -------
    step : (..., n) float64
    """
    jac = np.asarray(jacobian, dtype=np.float64)
    m = jac.shape[-2]
    jjt = jac @ np.swapaxes(jac, -1, -2) + damping * np.eye(m)
    e = np.asarray(error, dtype=np.float64)
    if jac.ndim == 2:
        return np.asarray(jac.T @ np.linalg.solve(jjt, e))
    y = np.linalg.solve(jjt, e[..., None])[..., 0]
    return np.asarray(np.einsum("...ji,...j->...i", jac, y))
