"""Robot self-filter: remove the robot's own pixels from a measured depth frame the way a real
system does (ROS ``robot_self_filter``, MoveIt's depth self-filter), never with simulator masks.

Render the robot's model (:class:`recon.sensor.Scene` of its links) at the *believed* link poses
(forward kinematics of the encoder readings) from the *believed* camera pose, then drop every
measured pixel that lies on the rendered robot or behind it, within ``margin``. What lies in
front of the robot by more than the margin (the held object in front of the gripper) is kept.
The rendered robot silhouette is grown by ``dilation`` pixels first, which absorbs the sensor's
lateral noise, edge pixels and small calibration errors.

A calibration error of ~1-2 cm is more than that dilation absorbs: slivers of the fingers then
survive in every frame, and the object is placed off the gripper by the same error.
:func:`register_robot` removes it the way the paper's DART arm tracker did: it registers the
robot's model (at the believed joint angles) to the measured depth by point-to-plane ICP and
returns the camera pose under which the two agree.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from recon import _core
from recon.spatial import rotation_from_vector, rotation_vector

__all__ = ["RobotRegistration", "register_robot", "self_filter"]


def _grow_nearest(depth: NDArray[np.float64], radius: int) -> NDArray[np.float64]:
    """Minimum filter with a square ``(2 radius + 1)^2`` window (inf outside the image)."""
    if radius == 0:
        return depth
    from scipy.ndimage import minimum_filter  # separable: rows, then columns (min is exact)

    return np.asarray(minimum_filter(depth, size=2 * radius + 1, mode="constant",
                                     cval=np.inf))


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


@dataclass(frozen=True)
class RobotRegistration:
    """Result of :func:`register_robot`.

    Attributes
    ----------
    world_from_camera : (4, 4) float64
        The registered camera pose (the believed one when not ``accepted``).
    accepted : bool
        Enough robot pixels agreed with the model and the correction stayed within bounds.
    reason : str
        ``"ok"``, ``"too_few_correspondences"`` or ``"correction_too_large"``.
    n_inliers : int
        Robot pixels used in the last iteration.
    rms_before, rms_after : float, metres
        Point-to-plane RMS of the inliers at the believed and at the registered pose.
    translation, rotation : float, metres and radians
        Size of the correction (camera centre moved; angle turned).
    """

    world_from_camera: NDArray[np.float64]
    accepted: bool
    reason: str
    n_inliers: int
    rms_before: float
    rms_after: float
    translation: float
    rotation: float


def register_robot(depth: ArrayLike, render: Callable[[NDArray[np.float64]], Any],
                   intrinsics: Any, world_from_camera: ArrayLike, stride: int = 2,
                   iterations: int = 12, max_distance: float = 0.04, min_distance: float = 0.01,
                   huber: float = 0.004, prior_translation_sigma: float = 0.02,
                   prior_rotation_sigma: float = 0.02, min_inliers: int = 400,
                   max_translation: float = 0.06, max_rotation: float = 0.08,
                   rerender_every: int = 4) -> RobotRegistration:
    """Register the robot's model to a measured depth frame: the camera pose under which the
    robot rendered at its believed joint angles matches what the camera measured.

    Point-to-plane ICP with projective association: the robot is rendered at the current
    pose every ``rerender_every`` iterations, and in between its rendered points move with
    the correction and are projected into the measured frame (a render costs ~20 ms, an
    association ~2 ms; the visible surface hardly changes over a few millimetres). A model
    point at depth ``z`` is matched to the measured point of the pixel it projects to when
    the depths differ by less than the association distance (``max_distance`` down to
    ``min_distance``, so the first iterations can bridge a 2-3 cm
    calibration error and the last ones ignore the held object and the background); Huber
    weights; a Gaussian prior on the correction (``prior_*_sigma``, against the point
    residuals' ``huber``) holds the directions the visible links leave open.

    Parameters
    ----------
    depth : (H, W) float64, metres; ``inf``/``0``/NaN invalid
    render : callable ``world_from_camera -> SceneRender`` of the robot alone (believed joints)
        at a camera of stride ``stride`` on the same intrinsics.
    intrinsics : object with fx, fy, cx, cy
    world_from_camera : (4, 4) float64, the believed camera pose (the start)
    stride : int, the render's pixel stride
    rerender_every : int >= 1, iterations between renders (1: a render per iteration)

    Returns a :class:`RobotRegistration`.
    """
    d, w_c0 = _check_registration(depth, world_from_camera, max_distance=max_distance,
                                  min_distance=min_distance, huber=huber,
                                  prior_translation_sigma=prior_translation_sigma,
                                  prior_rotation_sigma=prior_rotation_sigma)
    k = (float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy))
    prior = np.diag([(huber / prior_rotation_sigma) ** 2] * 3
                    + [(huber / prior_translation_sigma) ** 2] * 3)
    _check_count("rerender_every", rerender_every)
    w_c = w_c0.copy()
    total = np.eye(4)  # measured camera frame from the believed one
    model = _model_points(render(w_c), k, stride)  # in the camera frame at `total`
    at = total.copy()  # the correction the model was rendered at
    n = 0

    def equations(gate: float) -> tuple[NDArray[np.float64], NDArray[np.float64], int, float]:
        """Normal equations of the matches within ``gate`` at the current correction."""
        jtj, jtr, count, sum_sq = _core.point_to_plane_normal_equations(
            d, k, model[0], model[1], total @ np.linalg.inv(at), gate, huber)
        return jtj, jtr, int(count), float(sum_sq)

    rms_before = _rms(*equations(min_distance)[2:])
    for it in range(iterations):
        if it > 0 and it % rerender_every == 0:
            model, at = _model_points(render(w_c), k, stride), total.copy()
        gate = max(min_distance, max_distance * (1.0 - it / max(iterations - 3, 1)))
        jtj, jtr, n, _ = equations(gate)
        if n < min_inliers:
            break
        step = _gauss_newton_step(jtj, jtr, prior, total)
        delta = np.eye(4)
        delta[:3, :3], delta[:3, 3] = rotation_from_vector(step[:3]), step[3:]
        total = delta @ total
        w_c = w_c0 @ np.linalg.inv(total)
        if np.linalg.norm(step) < 1e-6:
            break
    if n < min_inliers:
        return RobotRegistration(w_c0, False, "too_few_correspondences", n, rms_before,
                                 rms_before, 0.0, 0.0)
    _, _, n_last, sum_sq = equations(min_distance)
    rms_after = _rms(n_last, sum_sq)
    moved = float(np.linalg.norm(w_c[:3, 3] - w_c0[:3, 3]))
    turned = float(np.linalg.norm(rotation_vector(total[:3, :3])))
    if moved > max_translation or turned > max_rotation:
        return RobotRegistration(w_c0, False, "correction_too_large", n_last, rms_before,
                                 rms_before, moved, turned)
    return RobotRegistration(w_c, True, "ok", n_last, rms_before, rms_after, moved, turned)


def _rms(count: int, sum_sq: float) -> float:
    return float(np.sqrt(sum_sq / count)) if count else float("nan")


def _gauss_newton_step(jtj: NDArray[np.float64], jtr: NDArray[np.float64],
                       prior: NDArray[np.float64], total: NDArray[np.float64]
                       ) -> NDArray[np.float64]:
    """The twist (omega, v) that lowers the Huber-weighted point-to-plane residuals (normal
    equations ``jtj``, ``jtr``), with the prior pulling the accumulated correction ``total``
    towards zero."""
    acc = np.concatenate([rotation_vector(total[:3, :3]), total[:3, 3]])
    return np.asarray(np.linalg.solve(jtj + prior, jtr - prior @ acc))


def _check_registration(depth: ArrayLike, world_from_camera: ArrayLike, **positive: float
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    d = np.ascontiguousarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"invalid argument `depth`: expected shape (H, W), got {d.shape}")
    w_c0 = np.asarray(world_from_camera, dtype=np.float64)
    if w_c0.shape != (4, 4) or not np.isfinite(w_c0).all():
        raise ValueError("invalid argument `world_from_camera`: expected a finite (4, 4) pose")
    for name, value in positive.items():
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"invalid argument `{name}`: must be finite and > 0, got {value}")
    return d, w_c0


def _check_count(name: str, value: Any) -> None:
    if not (isinstance(value, int | np.integer) and value >= 1):
        raise ValueError(f"invalid argument `{name}`: must be an integer >= 1, got {value!r}")


def _model_points(r: Any, k: tuple[float, ...], stride: int
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points and normals (camera frame) of the robot pixels of a render ``r`` at ``stride``."""
    fx, fy, cx, cy = k
    rows, cols = np.nonzero(np.isfinite(r.depth))
    u, v, z = cols * stride, rows * stride, r.depth[rows, cols]
    x = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
    nrm = r.normal[rows, cols]
    good = np.isfinite(nrm).all(axis=1)
    return x[good], nrm[good]
