"""When the camera records while the object is carried: the capture policy.

``per-waypoint`` records after every waypoint of the planned trajectory and at
``steps_between`` configurations between consecutive waypoints, so a planner with more
waypoints (rotate-180 prepends its wrist turn) gets more frames. ``equal-frames`` records
``n_frames`` frames evenly spaced in execution time along the executed path, the same number for
every planner: the arm moves each segment at a fixed top joint speed, so execution time is
proportional to the path's max-norm joint length, and frames evenly spaced in it are what a
camera at a fixed frame rate, subsampled to ``n_frames``, would give. Either way the path the
arm follows is the planned one (capture points are inserted on its straight joint-space
segments).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.settings import check_choice, check_non_negative, check_positive
from recon.validation import as_array

__all__ = ["CAPTURE_POLICIES", "CaptureSettings", "capture_schedule"]

CAPTURE_POLICIES = ("per-waypoint", "equal-frames")


@dataclass(frozen=True)
class CaptureSettings:
    """Which frames the camera records while the object is carried (config ``[capture]``).

    Attributes
    ----------
    policy : {"per-waypoint", "equal-frames"}
    n_frames : int
        ``equal-frames``: frames over the transport (the last at the goal).
    steps_between : int
        ``per-waypoint``: extra frames between consecutive waypoints.
    """

    policy: str = "equal-frames"
    n_frames: int = 20
    steps_between: int = 1

    def __post_init__(self) -> None:
        check_choice(self, "policy", CAPTURE_POLICIES)
        check_positive(self, "n_frames")
        check_non_negative(self, "steps_between")


def _insert(q_start: np.ndarray, trajectory: np.ndarray,
            times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints with capture configurations inserted at path parameters ``times`` (in units
    of cumulative segment length), and the capture mask; captures on a waypoint mark it."""
    points = np.vstack([q_start[None], trajectory])
    seg = np.max(np.abs(np.diff(points, axis=0)), axis=1)
    ends = np.cumsum(seg)
    path, mask = [], []
    k = 0
    for i, q in enumerate(trajectory):
        start = ends[i] - seg[i]
        while k < len(times) and times[k] < ends[i] - 1e-12:
            f = (times[k] - start) / seg[i] if seg[i] > 0 else 1.0
            path.append(points[i] + f * (q - points[i]))
            mask.append(True)
            k += 1
        path.append(q)
        mask.append(False)
        while k < len(times) and abs(times[k] - ends[i]) <= 1e-12:
            if mask[-1]:  # several frames at one configuration (a path of zero length)
                path.append(q)
                mask.append(True)
            mask[-1] = True
            k += 1
    return np.array(path), np.array(mask, dtype=bool)


def capture_schedule(q_start: np.ndarray, trajectory: np.ndarray,
                     settings: CaptureSettings | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The waypoints to execute and which of them the camera records after reaching.

    Parameters
    ----------
    q_start : (n,) float64, radians, the configuration the motion starts from
    trajectory : (M, n) float64, radians, the planned waypoints (q_start excluded)
    settings : CaptureSettings

    Returns
    -------
    path : (P, n) float64, the planned waypoints with capture configurations inserted on the
        straight joint-space segments between them (the executed path is unchanged)
    capture : (P,) bool, record a frame after reaching ``path[p]``
    """
    s = settings or CaptureSettings()
    traj = as_array(trajectory, "trajectory", (None, None), min_rows=1)
    q0 = as_array(q_start, "q_start", (traj.shape[1],))
    points = np.vstack([q0[None], traj])
    seg = np.max(np.abs(np.diff(points, axis=0)), axis=1)
    if s.policy == "per-waypoint":
        fractions = np.arange(1, s.steps_between + 1) / (s.steps_between + 1)
        starts = np.cumsum(seg) - seg
        between = [starts[i] + f * seg[i] for i in range(1, len(traj)) for f in fractions]
        return _insert(q0, traj, np.sort(np.concatenate([between, np.cumsum(seg)])))
    total = float(seg.sum())
    times = total * np.arange(1, s.n_frames + 1) / s.n_frames
    return _insert(q0, traj, times)
