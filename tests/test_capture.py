"""Tests for recon.capture: equal frame counts across planners, the path unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from recon.capture import CaptureSettings, capture_schedule


def _on_polyline(points: np.ndarray, q: np.ndarray) -> bool:
    for a, b in zip(points[:-1], points[1:], strict=True):
        d = b - a
        t = np.clip(np.dot(q - a, d) / max(np.dot(d, d), 1e-300), 0.0, 1.0)
        if np.linalg.norm(a + t * d - q) < 1e-9:
            return True
    return False


@pytest.mark.parametrize("m", [1, 4, 9, 13])
def test_equal_frames_gives_the_same_count_evenly_in_time(m):
    rng = np.random.default_rng(m)
    q0 = rng.uniform(-1, 1, 7)
    traj = q0 + np.cumsum(rng.normal(0, 0.3, (m, 7)), axis=0)
    path, capture = capture_schedule(q0, traj, CaptureSettings(n_frames=17))
    assert capture.sum() == 17 and capture[-1]  # the last frame at the goal
    # the executed path passes through every planned waypoint, in order, and only along the
    # planned segments
    idx = [int(np.nonzero(np.all(np.isclose(path, q), axis=1))[0][0]) for q in traj]
    assert idx == sorted(idx)
    points = np.vstack([q0[None], traj])
    assert all(_on_polyline(points, q) for q in path)
    # evenly spaced in execution time (max-norm joint length along the path)
    full = np.vstack([q0[None], path])
    t = np.concatenate([[0.0], np.cumsum(np.max(np.abs(np.diff(full, axis=0)), axis=1))])[1:]
    gaps = np.diff(np.concatenate([[0.0], t[capture]]))
    assert np.allclose(gaps, gaps[0], rtol=1e-9)


def test_per_waypoint_counts_waypoints_and_steps_between():
    q0 = np.zeros(7)
    traj = np.cumsum(np.full((9, 7), 0.1), axis=0)
    path, capture = capture_schedule(q0, traj, CaptureSettings(policy="per-waypoint",
                                                               steps_between=1))
    assert capture.sum() == 9 + 8 and capture.all()
    assert np.allclose(path[1], 0.5 * (traj[0] + traj[1]))  # no frame before waypoint 1
    _, capture = capture_schedule(q0, traj, CaptureSettings(policy="per-waypoint",
                                                            steps_between=0))
    assert capture.sum() == 9


def test_bad_capture_settings_and_input():
    with pytest.raises(ValueError, match="`policy`"):
        CaptureSettings(policy="sometimes")
    with pytest.raises(ValueError, match="`n_frames`"):
        CaptureSettings(n_frames=0)
    with pytest.raises(ValueError, match="`trajectory`"):
        capture_schedule(np.zeros(7), np.full((3, 7), np.nan))
    with pytest.raises(ValueError, match="`q_start`"):
        capture_schedule(np.zeros(6), np.zeros((3, 7)))


def test_a_path_of_zero_length_still_gets_every_frame():
    path, capture = capture_schedule(np.zeros(7), np.zeros((3, 7)), CaptureSettings(n_frames=5))
    assert capture.sum() == 5 and np.all(path == 0.0)
