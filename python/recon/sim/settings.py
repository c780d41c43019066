"""Settings of the simulated world and of frame capture (no PyBullet import here)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["WorldSettings"]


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
