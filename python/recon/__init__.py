"""recon: building 3D object models during manipulation by reconstruction-aware trajectory
optimisation (Huang & Hermans).

Modules map onto the data flow (see ARCHITECTURE.md): :mod:`recon.gpis`, :mod:`recon.raycast`,
:mod:`recon.sim`, :mod:`recon.perception`, :mod:`recon.planning`, :mod:`recon.reconstruct`,
:mod:`recon.evaluate`, :mod:`recon.experiment`, :mod:`recon.cli`.

The compiled core (``recon._core``) is imported lazily by the modules that need it, so the pure
Python parts (simulation, reconstruction, evaluation) import without it.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("recon-trajopt")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+source"

__all__ = ["__version__"]
