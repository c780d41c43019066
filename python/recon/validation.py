"""Argument validation for the public Python API: one place, one message style.

Every public function normalises its array arguments here, so a caller sees the same message
shape the Rust core uses: ``invalid argument `points`: must have shape (n, 3), got (5, 2)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["as_array", "as_points", "as_transform", "invalid", "positive"]


def invalid(name: str, message: str) -> ValueError:
    """The ValueError for a bad argument ``name`` (to ``raise``)."""
    return ValueError(f"invalid argument `{name}`: {message}")


def as_array(
    value: Any,
    name: str,
    shape: tuple[int | None, ...],
    *,
    finite: bool = True,
    min_rows: int = 0,
) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (``None`` = any length along that axis).

    Raises
    ------
    ValueError
        Naming ``name``: not numeric, wrong shape, fewer than ``min_rows`` rows, or (with
        ``finite``) NaN / inf entries.
    """
    raw = np.asarray(value) if not isinstance(value, np.ndarray) else value
    if raw.dtype.kind not in "fiu" and raw.size:
        raise invalid(name, f"must be a real numeric array, got dtype {raw.dtype}")
    try:
        arr = np.ascontiguousarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise invalid(name, f"must be a float array of shape {_shape_text(shape)}") from exc
    if arr.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, arr.shape, strict=True)
    ):
        raise invalid(name, f"must have shape {_shape_text(shape)}, got {arr.shape}")
    if arr.ndim and len(arr) < min_rows:
        raise invalid(name, f"needs at least {min_rows} rows, got {len(arr)}")
    if finite and not np.all(np.isfinite(arr)):
        raise invalid(name, "contains NaN or inf")
    return arr


def as_points(value: Any, name: str, *, min_count: int = 0) -> np.ndarray:
    """``value`` as finite (n, 3) float64 points with n >= ``min_count``."""
    if min_count == 0 and np.size(value) == 0:
        return np.zeros((0, 3))
    return as_array(value, name, (None, 3), min_rows=min_count)


def as_transform(value: Any, name: str, *, rigid: bool = True, atol: float = 1e-5) -> np.ndarray:
    """``value`` as a finite (4, 4) homogeneous transform (rigid unless ``rigid=False``)."""
    pose = as_array(value, name, (4, 4))
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0]):
        raise invalid(name, "must have last row [0, 0, 0, 1]")
    rot = pose[:3, :3]
    if rigid and (
        not np.allclose(rot.T @ rot, np.eye(3), atol=atol) or abs(np.linalg.det(rot) - 1) > atol
    ):
        raise invalid(name, "must be a rigid transform (orthonormal rotation, det +1)")
    return pose


def positive(value: Any, name: str) -> float:
    """``value`` as a finite float > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise invalid(name, f"must be a positive number, got {value!r}") from exc
    if not (np.isfinite(v) and v > 0.0):
        raise invalid(name, f"must be finite and > 0, got {value!r}")
    return v


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("n" if s is None else str(s) for s in shape) + ("," if len(shape) == 1
                                                                          else "") + ")"
