"""Settings of the simulated world and of frame capture (no PyBullet import here)."""

from __future__ import annotations

from dataclasses import dataclass

from recon.settings import check_non_negative

__all__ = ["CaptureSettings", "WorldSettings"]


@dataclass(frozen=True)
class WorldSettings:
    """The simulated world (config section ``[world]``).

    Attributes
    ----------
    gui : bool
        Open PyBullet's GUI instead of running headless.
    depth_noise : bool
        Seeded Kinect-like depth noise on every capture (the paper used a real sensor).
    """

    gui: bool = False
    depth_noise: bool = True


@dataclass(frozen=True)
class CaptureSettings:
    """Which frames the camera records while the object is carried (config ``[capture]``).

    Attributes
    ----------
    steps_between : int
        Extra frames captured between consecutive transition waypoints (0 = one frame per
        waypoint).
    """

    steps_between: int = 1

    def __post_init__(self) -> None:
        check_non_negative(self, "steps_between")
