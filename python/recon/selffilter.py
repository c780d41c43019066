"""Robot self-filter: remove the robot's own pixels from a measured depth frame the way a real
system does (ROS ``robot_self_filter``, MoveIt's depth self-filter), never with simulator masks.

Render the robot's model (:class:`recon.sensor.Scene` of its links) at the *believed* link poses
(forward kinematics of the encoder readings) from the *believed* camera pose, then drop every
measured pixel that lies on the rendered robot or behind it, within ``margin``. What lies in
front of the robot by more than the margin (the held object in front of the gripper) is kept.
The rendered robot silhouette is grown by ``dilation`` pixels first, which absorbs the sensor's
lateral noise, edge pixels and small calibration errors.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["self_filter"]


def _grow_nearest(depth: NDArray[np.float64], radius: int) -> NDArray[np.float64]:
    """Minimum filter with a square ``(2 radius + 1)^2`` window (inf outside the image)."""
    if radius == 0:
        return depth
    rows, cols = depth.shape
    pad = np.full((rows + 2 * radius, cols + 2 * radius), np.inf)
    pad[radius:radius + rows, radius:radius + cols] = depth
    out = np.full_like(depth, np.inf)
    for di in range(2 * radius + 1):
        for dj in range(2 * radius + 1):
            np.minimum(out, pad[di:di + rows, dj:dj + cols], out=out)
    return out


def self_filter(depth: ArrayLike, robot_depth: ArrayLike, margin: float = 0.03,
                dilation: int = 2) -> NDArray[np.bool_]:
    """Mask of the measured pixels to keep (not the robot).

    Parameters
    ----------
    depth : (H, W) float64, metres
        Measured z-depth; ``inf``/``0``/NaN = no measurement (never kept).
    robot_depth : (H, W) float64, metres
        z-depth of the robot model alone rendered at the believed link and camera poses
        (``inf`` where the robot is not), e.g.
        ``scene.subset(robot).render(camera, world_from_camera_believed, poses).depth``.
    margin : float, metres
        A pixel is the robot when ``depth >= robot_depth - margin`` (on it or behind it).
    dilation : int, pixels
        Grow the robot render by this many pixels (nearest robot depth wins) before the test.

    Returns
    -------
    keep : (H, W) bool
        True for valid measured pixels that are not the robot.

    Raises
    ------
    ValueError
        Shapes differ, negative or non-finite ``margin``, negative ``dilation``.
    """
    d = np.asarray(depth, dtype=np.float64)
    r = np.asarray(robot_depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"invalid argument `depth`: expected shape (H, W), got {d.shape}")
    if r.shape != d.shape:
        raise ValueError(f"invalid argument `robot_depth`: shape {r.shape} differs from "
                         f"`depth` {d.shape}")
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"invalid argument `margin`: must be finite and >= 0, got {margin}")
    if isinstance(dilation, bool) or int(dilation) != dilation or dilation < 0:
        raise ValueError(f"invalid argument `dilation`: expected an integer >= 0, got {dilation}")
    r = np.where(np.isfinite(r) & (r > 0), r, np.inf)
    grown = _grow_nearest(r, int(dilation))
    valid = np.isfinite(d) & (d > 0)
    with np.errstate(invalid="ignore"):
        robot = d >= grown - float(margin)
    return valid & ~robot
