"""The believed table box and view cone, re-exported from :mod:`recon.geometry` (they are plain
geometry, which the planners use too; the simulator builds its workspace from them)."""

from recon.geometry import TableBox, ViewCone

__all__ = ["TableBox", "ViewCone"]
