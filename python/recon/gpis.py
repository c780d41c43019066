"""Gaussian process implicit surface (GPIS) of an object (paper Section III, Eq. 17-18).

The GP models a signed implicit function ``f`` of a point ``x`` in the world frame: ``f < 0``
inside the object, ``f = 0`` on its surface and ``f > 0`` outside. The heavy lifting (kernels,
faer Cholesky, blocked prediction, entropy) is in the Rust crate ``gpis_core``; this module
validates input, builds the training set and assembles meshes.

Why augmentation
----------------
Surface points alone, all labelled 0, with a zero prior mean, give a posterior mean that is 0
near the data and decays to 0 away from it: the zero level set is meaningless. Following
Dragiev et al. (2011), :meth:`GPIS.fit` (``augment=True``, the default) therefore adds

* *interior* point(s) labelled with minus their distance to the nearest surface point (default:
  the centroid of the points; pass ``interior_points`` for partial views, where the centroid of
  the visible points can lie close to the surface), and
* an *exterior* shell of 26 points on the box of the data grown by ``exterior_margin``, labelled
  with plus their distance to the nearest surface point,

so the targets are a coarse signed distance. Alternatively (or additionally) a sphere or
ellipsoid prior mean (``prior_mean="sphere" | "ellipsoid"``, the original code's variant; Martens
et al. 2017) fitted to the points by PCA gives the sign far from the data. ``fit(points,
values=y)`` is plain GP regression on exactly ``(points, y)``: no augmentation.

Entropy
-------
:meth:`GPIS.conditional_entropy` is ``H(S_c | S_t) = 1/2 ln((2 pi e)^k |Sigma|)`` with
``k = |S_c|`` (the paper prints the exponent as 3; it is ``k``) and ``Sigma`` the posterior
covariance of Eq. 18 with the likelihood noise on its diagonal, as in the original code. The
log-determinant comes from a Cholesky factor. For many subsets of one candidate set use
:meth:`GPIS.entropy_context`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from recon.settings import check_choice, check_positive
from recon.validation import as_array, invalid, positive

__all__ = ["GPIS", "EntropyContext", "GPISSettings", "KERNELS", "PRIOR_MEANS"]

KERNELS: tuple[str, ...] = ("se", "matern52", "thin_plate")
"""Kernel names: squared exponential (the paper's), Matern 5/2, thin-plate (Williams &
Fitzgibbon 2006; ``length_scale`` is its radius ``R``, which must exceed the data's diameter)."""

PRIOR_MEANS: tuple[str, ...] = ("zero", "sphere", "ellipsoid")

_FORMAT_VERSION = 1


@dataclass(frozen=True)
class GPISSettings:
    """The GPIS of the first view (config section ``[gpis]``; the original code's values).

    Attributes
    ----------
    kernel : {"se", "matern52", "thin_plate"}
    length_scale : float, metres
    variance : float
        Signal variance.
    noise : float
        Likelihood variance (diagonal of K and of the entropy's covariance).
    prior_mean : {"zero", "sphere", "ellipsoid"}
        ``"zero"`` is the paper's.
    surface_resolution : float, metres
        Marching-cubes grid spacing of the estimated surface S_e.
    fit_voxel : float, metres
        The segmented cloud is voxel-downsampled to this before fitting (exact GP: O(n^3)).
    max_memory_gb : float, gigabytes
        Bound on the memory one GPIS operation may need (``16 n^2`` bytes for a fit on ``n``
        points); a larger request fails at once with a ValueError naming this setting.
    object_frame : {"pca", "upright"}
        The estimated object pose x_c* (Alg. 1 line 2): the paper's PCA of the estimated
        surface, or "upright": one axis along the measured table normal and PCA in the table
        plane (see :meth:`GPIS.centroid_pose`).
    """

    kernel: str = "se"
    length_scale: float = 0.1
    variance: float = 2.0
    noise: float = 0.1
    prior_mean: str = "zero"
    surface_resolution: float = 0.005
    fit_voxel: float = 0.01
    max_memory_gb: float = 8.0
    object_frame: str = "pca"

    def __post_init__(self) -> None:
        check_choice(self, "object_frame", ("pca", "upright"))
        check_choice(self, "kernel", KERNELS)
        check_choice(self, "prior_mean", PRIOR_MEANS)
        check_positive(self, "length_scale", "variance", "noise", "surface_resolution",
                       "fit_voxel", "max_memory_gb")


def _core() -> Any:
    from recon import _core  # imported lazily so `import recon` works without a build

    return _core


def _as_points(name: str, a: npt.ArrayLike, *, min_rows: int = 1) -> np.ndarray:
    """Validate an (m, 3) real array and return it as C-contiguous float64."""
    return as_array(a, name, (None, 3), min_rows=min_rows)


def _as_values(name: str, a: npt.ArrayLike, n: int) -> np.ndarray:
    return as_array(a, name, (n,))


def _positive(name: str, v: float) -> float:
    return positive(v, name)


def _as_indices(name: str, a: npt.ArrayLike) -> np.ndarray:
    arr = np.asarray(a)
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype.kind not in "iu":
        raise invalid(name, f"must be an integer array, got dtype {arr.dtype}")
    if arr.ndim != 1:
        raise invalid(name, f"must be 1-D, got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def _pca_frame(points: np.ndarray, weights: np.ndarray | None = None,
               up: np.ndarray | None = None):
    """Weighted centroid, right-handed rotation (columns = principal axes, decreasing variance)
    and the variances along those axes.

    With ``up`` (a unit vector, e.g. the table normal) one axis is ``up`` and the other two are
    the principal axes of the points projected on the plane normal to it: an object resting on
    a table stands on a face, whereas the PCA of a one-view surface tilts the axes towards the
    side that was seen (a standing cracker box got a closing axis 29 degrees off horizontal and
    the jaws closed over its edge).
    """
    w = np.ones(len(points)) if weights is None else weights
    w = w / w.sum()
    centre = w @ points
    d = points - centre
    cov = (d * w[:, None]).T @ d
    if up is None:
        evals, evecs = np.linalg.eigh(cov)
    else:
        u = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        basis = np.column_stack([e1, np.cross(u, e1)])
        h_evals, h_vecs = np.linalg.eigh(basis.T @ cov @ basis)
        evecs = np.column_stack([basis @ h_vecs, u])
        evals = np.append(h_evals, u @ cov @ u)
    order = np.argsort(evals)[::-1]
    evals = np.clip(evals[order], 0.0, None)
    axes = evecs[:, order]
    for c in range(2):  # deterministic signs: largest component of each axis positive
        if axes[np.argmax(np.abs(axes[:, c])), c] < 0:
            axes[:, c] = -axes[:, c]
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    return centre, axes, evals


class EntropyContext:
    """Posterior covariance of a candidate set ``S_e`` given the training set, precomputed once
    (``m x m``), so that the entropy of any subset ``S_c`` of ``S_e`` costs a gather and a
    ``k x k`` Cholesky log-determinant. Build with :meth:`GPIS.entropy_context`.
    """

    def __init__(self, inner: Any, points_e: np.ndarray) -> None:
        self._inner = inner
        self.points_e = points_e
        """(m, 3) float64, metres: the candidate points (world frame)."""

    def __len__(self) -> int:
        return len(self._inner)

    def entropy(self, indices: npt.ArrayLike) -> float:
        """Conditional entropy ``H(S_c | S_t)`` (nats) of ``S_c = points_e[indices]``.

        Parameters
        ----------
        indices : (k,) int
            Indices into ``points_e``; duplicates count once (``S_c`` is a set). An empty set
            has entropy 0.

        Returns
        -------
        float
            ``1/2 ln((2 pi e)^k |Sigma_{S_c|S_t}|)``, Eq. 17-18, noise on the diagonal.
        """
        return float(self._inner.entropy(_as_indices("indices", indices)))

    def entropy_many(self, subsets: Sequence[npt.ArrayLike]) -> np.ndarray:
        """Entropies of many index sets, in parallel in Rust with the GIL released.

        Parameters
        ----------
        subsets : sequence of (k_t,) int arrays
            One index set per trajectory (as from ``vis.indices(t)``).

        Returns
        -------
        (T,) float64
            ``H(S_c^t | S_t)`` for each set, nats.
        """
        if isinstance(subsets, np.ndarray) and subsets.ndim == 2:
            subsets = list(subsets)
        sets = [_as_indices(f"subsets[{t}]", s) for t, s in enumerate(subsets)]
        return np.asarray(self._inner.entropy_many(sets))

    def covariance(self) -> np.ndarray:
        """(m, m) float64: the posterior covariance of ``S_e`` with noise on the diagonal."""
        return np.asarray(self._inner.covariance())


class GPIS:
    """Gaussian process implicit surface, exact GP on the Rust core.

    Parameters
    ----------
    kernel : {"se", "matern52", "thin_plate"}
        Covariance function. ``"se"`` is ``variance * exp(-r^2 / (2 length_scale^2))``.
    length_scale : float, metres
        Kernel length scale (the thin-plate kernel's radius ``R``). Default 0.1 (original code).
    variance : float
        Signal variance ``k(x, x)``. Default 2.0 (original code).
    noise : float
        Likelihood variance added to the diagonal of ``K`` (scikit-learn's ``alpha``) and to the
        diagonal of the entropy's covariance. Default 0.1 (original code).
    prior_mean : {"zero", "sphere", "ellipsoid"}
        Prior mean of ``f``. ``"zero"`` (default, the paper); ``"sphere"``/``"ellipsoid"`` fit a
        sphere / a PCA ellipsoid to the points and use its approximate signed distance.
    augment : bool
        Add the interior/exterior points described in the module docstring when
        :meth:`fit` is called without ``values`` (default True).
    exterior_margin : float, metres
        How far outside the data's box the exterior shell lies (default 0.05).

    Attributes
    ----------
    length_scale_, variance_, noise_ : float
        The hyperparameters of the fitted model: the constructor's values after :meth:`fit`,
        the maximum-likelihood ones after :meth:`optimize` (the constructor's parameters are
        never changed, as in scikit-learn).
    points_in_world : (n, 3) float64
        The surface points given to :meth:`fit`.
    training_points : (N, 3) float64
        All training inputs (surface points plus augmentation).
    training_values : (N,) float64
        Their targets.
    """

    def __init__(
        self,
        kernel: str = "se",
        length_scale: float = 0.1,
        variance: float = 2.0,
        noise: float = 0.1,
        *,
        prior_mean: str = "zero",
        augment: bool = True,
        exterior_margin: float = 0.05,
        max_memory_gb: float = 8.0,
    ) -> None:
        if kernel not in KERNELS:
            raise invalid("kernel", f"must be one of {KERNELS}, got {kernel!r}")
        if prior_mean not in PRIOR_MEANS:
            raise invalid("prior_mean", f"must be one of {PRIOR_MEANS}, got {prior_mean!r}")
        self.kernel = kernel
        self.length_scale = _positive("length_scale", length_scale)
        self.variance = _positive("variance", variance)
        self.noise = _positive("noise", noise)
        self.prior_mean = prior_mean
        self.augment = bool(augment)
        self.exterior_margin = _positive("exterior_margin", exterior_margin)
        self.max_memory_gb = _positive("max_memory_gb", max_memory_gb)
        self._model: Any = None
        self._prior: dict[str, np.ndarray] | None = None
        self._surface_cache: Any = None
        self.points_in_world: np.ndarray = np.zeros((0, 3))
        self.training_points: np.ndarray = np.zeros((0, 3))
        self.training_values: np.ndarray = np.zeros(0)
        self.length_scale_ = self.variance_ = self.noise_ = float("nan")

    @classmethod
    def from_settings(cls, settings: GPISSettings) -> GPIS:
        """An unfitted GPIS with the kernel, hyperparameters and prior mean of ``settings``."""
        return cls(settings.kernel, settings.length_scale, settings.variance, settings.noise,
                   prior_mean=settings.prior_mean, max_memory_gb=settings.max_memory_gb)

    # ------------------------------------------------------------------ fitting
    def fit(
        self,
        points_in_world: npt.ArrayLike,
        values: npt.ArrayLike | None = None,
        *,
        interior_points: npt.ArrayLike | None = None,
    ) -> GPIS:
        """Fit the GP.

        Parameters
        ----------
        points_in_world : (n, 3) float, metres
            Surface points (labelled 0), or, with ``values``, arbitrary training inputs.
        values : (n,) float, optional
            Targets for plain GP regression on exactly ``(points, values)``: no augmentation.
        interior_points : (p, 3) float, metres, optional
            Points known to be inside the object (used only for the augmented fit; default: the
            centroid of ``points_in_world``).

        Returns
        -------
        GPIS
            ``self``.
        """
        if values is None:
            pts = _as_points("points_in_world", points_in_world, min_rows=4 if self.augment else 1)
            x, y = (
                self._augment(pts, interior_points) if self.augment else (pts, np.zeros(len(pts)))
            )
        else:
            pts = _as_points("points_in_world", points_in_world)
            y = _as_values("values", values, len(pts))
            x = pts
        self._prior = self._fit_prior(pts)
        self._fit_arrays(pts, x, y, (self.length_scale, self.variance, self.noise))
        return self

    def _augment(self, pts: np.ndarray, interior_points: npt.ArrayLike | None):
        from scipy.spatial import cKDTree

        tree = cKDTree(pts)
        if interior_points is None:
            inner = pts.mean(axis=0, keepdims=True)
        else:
            inner = _as_points("interior_points", interior_points)
        lo = pts.min(axis=0) - self.exterior_margin
        hi = pts.max(axis=0) + self.exterior_margin
        centre = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo)
        corners = np.array(
            [[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if i or j or k],
            dtype=np.float64,
        )
        outer = centre + corners * half
        d_in, _ = tree.query(inner)
        d_out, _ = tree.query(outer)
        x = np.concatenate([pts, inner, outer])
        y = np.concatenate([np.zeros(len(pts)), -np.asarray(d_in), np.asarray(d_out)])
        if not np.isfinite(y).all():  # squared distances overflow beyond ~1e154 m
            raise invalid("points_in_world", "coordinates too large: distances between the "
                          f"points overflow (largest |x| = {np.abs(pts).max():.3g} m)")
        return np.ascontiguousarray(x), y

    def _check_memory(self, n_bytes: float, what: str, argument: str) -> None:
        """Fail before allocating when ``what`` needs more than ``max_memory_gb``."""
        if n_bytes > self.max_memory_gb * 1e9:
            raise invalid(argument, f"{what} needs {n_bytes / 1e9:.3g} GB, more than the bound "
                          f"gpis.max_memory_gb = {self.max_memory_gb:g} GB; use fewer points "
                          "(e.g. a coarser gpis.fit_voxel) or raise gpis.max_memory_gb")

    def _fit_prior(self, pts: np.ndarray) -> dict[str, np.ndarray] | None:
        if self.prior_mean == "zero":
            return None
        centre, axes, evals = _pca_frame(pts)
        if self.prior_mean == "sphere":
            r = float(np.linalg.norm(pts - centre, axis=1).mean())
            semi = np.full(3, max(r, 1e-3))
            axes = np.eye(3)
        else:
            # Surface points of an ellipsoid have E[q_c^2] = a_c^2 / 3 along each axis.
            semi = np.maximum(np.sqrt(3.0 * evals), 1e-3)
        return {"centre": centre, "rotation": axes, "semi_axes": semi}

    def _fit_arrays(self, surface: np.ndarray, x: np.ndarray, y: np.ndarray,
                    hyper: tuple[float, float, float]) -> None:
        n = len(x)
        self._check_memory(16.0 * n * n, f"a GPIS of n = {n} training points (K and its "
                           "Cholesky factor, 16 n^2 bytes)", "points_in_world")
        prior = self._prior or {}
        self._model = _core().GpModel.fit(
            x,
            np.ascontiguousarray(y, dtype=np.float64),
            self.kernel,
            *hyper,
            prior_centre=prior["centre"].tolist() if prior else None,
            prior_rotation=prior["rotation"].tolist() if prior else None,
            prior_semi_axes=prior["semi_axes"].tolist() if prior else None,
        )
        self.points_in_world = surface
        self.training_points = x
        self.training_values = np.asarray(y, dtype=np.float64)
        self.length_scale_, self.variance_, self.noise_ = (float(h) for h in hyper)
        self._surface_cache = None

    def _require_fit(self) -> Any:
        if self._model is None:
            raise RuntimeError("GPIS is not fitted: call fit(points) first")
        return self._model

    @property
    def jitter(self) -> float:
        """Diagonal jitter the Cholesky factorisation needed beyond ``noise`` (0 normally)."""
        return float(self._require_fit().jitter)

    # --------------------------------------------------------------- prediction
    def predict(self, query: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and latent variance of ``f``.

        Parameters
        ----------
        query : (m, 3) float, metres, world frame

        Returns
        -------
        mean : (m,) float64
        var : (m,) float64
            Variance of the latent ``f`` (without the noise; as scikit-learn's ``predict``).
        """
        model = self._require_fit()
        q = _as_points("query", query, min_rows=0)
        mean, var = model.predict(q, True)
        return np.asarray(mean), np.asarray(var)

    def predict_mean(self, query: npt.ArrayLike) -> np.ndarray:
        """(m,) float64: the posterior mean only (cheaper than :meth:`predict`)."""
        model = self._require_fit()
        mean, _ = model.predict(_as_points("query", query, min_rows=0), False)
        return np.asarray(mean)

    def mean_gradient(self, query: npt.ArrayLike) -> np.ndarray:
        """(m, 3) float64: gradient of the posterior mean, 1/metre units of ``f``."""
        model = self._require_fit()
        return np.asarray(model.mean_gradient(_as_points("query", query, min_rows=0)))

    def normals(self, query: npt.ArrayLike) -> np.ndarray:
        """(m, 3) float64: unit outward normals, the normalised gradient of the mean (zero rows
        where the gradient vanishes)."""
        g = self.mean_gradient(query)
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        return np.divide(g, norm, out=np.zeros_like(g), where=norm > 0)

    def posterior_covariance(self, points: npt.ArrayLike, add_noise: bool = True) -> np.ndarray:
        """(m, m) float64: posterior covariance at ``points`` (m, 3), with ``noise`` on the
        diagonal if ``add_noise`` (Eq. 18)."""
        model = self._require_fit()
        pts = _as_points("points", points)
        self._check_covariance_memory(len(pts), "points")
        return np.asarray(model.posterior_covariance(pts, add_noise))

    def _check_covariance_memory(self, m: int, argument: str) -> None:
        n = int(self._require_fit().n)
        self._check_memory(8.0 * (n * m + 2.0 * m * m), f"the posterior covariance of m = {m} "
                           f"points given n = {n} (8 (n m + 2 m^2) bytes)", argument)

    # -------------------------------------------------------------- likelihood
    def log_marginal_likelihood(self) -> float:
        """``log p(y | X, theta)`` of the current fit (nats)."""
        return float(self._require_fit().log_marginal_likelihood())

    def log_marginal_likelihood_gradient(self) -> np.ndarray:
        """(3,) float64: gradient of the LML in ``(log length_scale, log variance, log noise)``."""
        return np.asarray(self._require_fit().log_marginal_likelihood_gradient())

    def optimize(
        self,
        *,
        optimize_noise: bool = True,
        bounds: dict[str, tuple[float, float]] | None = None,
        maxiter: int = 100,
    ) -> dict[str, float]:
        """Maximise the log marginal likelihood over the hyperparameters (scipy L-BFGS-B on the
        Rust value and gradient, log-parameterised), then keep the refitted model.

        Parameters
        ----------
        optimize_noise : bool
            Also fit ``noise`` (default True); otherwise it stays fixed.
        bounds : dict, optional
            ``{"length_scale": (lo, hi), "variance": (lo, hi), "noise": (lo, hi)}`` in natural
            units; defaults (1e-3, 10), (1e-4, 1e3), (1e-8, 10).
        maxiter : int
            L-BFGS-B iteration cap.

        Returns
        -------
        dict
            ``length_scale``, ``variance``, ``noise``, ``log_marginal_likelihood``.
        """
        from scipy.optimize import minimize

        self._require_fit()
        x, y = self.training_points, self.training_values
        b = {"length_scale": (1e-3, 10.0), "variance": (1e-4, 1e3), "noise": (1e-8, 10.0)}
        b.update(bounds or {})
        names = ["length_scale", "variance"] + (["noise"] if optimize_noise else [])
        for k in names:
            lo, hi = b[k]
            _positive(f"bounds[{k!r}][0]", lo)
            _positive(f"bounds[{k!r}][1]", hi)
        prior = self._prior or {}
        core = _core()

        def model_for(theta: np.ndarray):
            p = dict(zip(names, np.exp(theta), strict=True))
            return core.GpModel.fit(
                x,
                y,
                self.kernel,
                p["length_scale"],
                p["variance"],
                p.get("noise", self.noise_),
                prior_centre=prior["centre"].tolist() if prior else None,
                prior_rotation=prior["rotation"].tolist() if prior else None,
                prior_semi_axes=prior["semi_axes"].tolist() if prior else None,
            )

        def objective(theta: np.ndarray):
            try:
                m = model_for(theta)
            except ArithmeticError:
                return 1e25, np.zeros_like(theta)
            g = np.asarray(m.log_marginal_likelihood_gradient())[: len(names)]
            return -m.log_marginal_likelihood(), -g

        theta0 = np.log([getattr(self, f"{k}_") for k in names])
        log_bounds = [(np.log(b[k][0]), np.log(b[k][1])) for k in names]
        res = minimize(
            objective,
            theta0,
            jac=True,
            method="L-BFGS-B",
            bounds=log_bounds,
            options={"maxiter": int(maxiter)},
        )
        fitted = dict(zip(names, (float(v) for v in np.exp(res.x)), strict=True))
        self._fit_arrays(self.points_in_world, x, y, (
            fitted["length_scale"], fitted["variance"], fitted.get("noise", self.noise_)))
        return {
            "length_scale": self.length_scale_,
            "variance": self.variance_,
            "noise": self.noise_,
            "log_marginal_likelihood": self.log_marginal_likelihood(),
        }

    # ------------------------------------------------------------------ surface
    def default_bounds(self, margin: float = 0.02) -> np.ndarray:
        """(2, 3) float64, metres: the box of the surface points grown by ``margin``."""
        self._require_fit()
        p = self.points_in_world
        return np.stack([p.min(axis=0) - margin, p.max(axis=0) + margin])

    def mean_on_grid(self, bounds: npt.ArrayLike,
                     resolution: float) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Posterior mean on the regular grid covering ``bounds``.

        Parameters
        ----------
        bounds : (2, 3) float, metres
            ``[min_corner, max_corner]``.
        resolution : float, metres
            Grid spacing.

        Returns
        -------
        values : (nx, ny, nz) float64
        axes : tuple of three 1-D arrays, the grid coordinates along x, y, z
        """
        model = self._require_fit()
        h = _positive("resolution", resolution)
        bnd = np.asarray(bounds, dtype=np.float64)
        if bnd.shape != (2, 3) or not np.isfinite(bnd).all() or np.any(bnd[1] <= bnd[0]):
            raise invalid("bounds", f"must be a finite (2, 3) array with max > min, got {bounds!r}")
        counts = np.floor((bnd[1] - bnd[0]) / h + 1e-9).astype(np.int64) + 1
        if np.prod(counts) > 200_000_000:
            raise invalid("resolution", f"{h} gives {counts.tolist()} grid points: too many")
        axes = tuple(bnd[0, d] + h * np.arange(max(int(counts[d]), 2)) for d in range(3))
        flat = model.mean_on_grid(*axes)
        grid = np.asarray(flat).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
        return grid, axes

    def surface(self, resolution: float = 0.005, bounds: npt.ArrayLike | None = None):
        """Mesh of the zero level set of the posterior mean, with per-vertex variance.

        The mean is evaluated on the grid (for the SE kernel by a separable GEMM per x-slab),
        meshed by scikit-image's marching cubes, and the exact latent variance is computed only
        at the vertices (blocked triangular solves).

        Parameters
        ----------
        resolution : float, metres
            Grid spacing (default 5 mm).
        bounds : (2, 3) float, metres, optional
            Box to mesh; default :meth:`default_bounds` (data box plus 2 cm).

        Returns
        -------
        trimesh.Trimesh
            Vertices in the world frame (metres), faces wound with outward normals;
            ``mesh.vertex_attributes["variance"]`` is (V,) float64.

        Raises
        ------
        RuntimeError
            If the mean has no zero crossing inside ``bounds``.
        """
        import trimesh
        from skimage.measure import marching_cubes

        bnd = self.default_bounds() if bounds is None else bounds
        vol, axes = self.mean_on_grid(bnd, resolution)
        if not (vol.min() < 0.0 < vol.max()):
            raise RuntimeError(
                "GPIS mean has no zero crossing inside bounds: no surface (check the fit's "
                "augmentation or prior mean)"
            )
        h = float(axes[0][1] - axes[0][0])
        verts, faces, _, _ = marching_cubes(
            vol, level=0.0, spacing=(h, h, h), gradient_direction="descent"
        )
        verts = verts + np.array([axes[0][0], axes[1][0], axes[2][0]])
        _, var = self._require_fit().predict(np.ascontiguousarray(verts), True)
        mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
        mesh.vertex_attributes["variance"] = np.asarray(var)
        self._surface_cache = mesh
        return mesh

    def centroid_pose(self, mesh: Any = None, up: npt.ArrayLike | None = None) -> np.ndarray:
        """World-from-object pose from PCA of the estimated surface (Alg. 1 line 2).

        Parameters
        ----------
        mesh : trimesh.Trimesh, optional
            Surface to use; default the last :meth:`surface` (computed at 5 mm if none).
        up : (3,) float, optional
            The support's normal: one axis is then ``up`` and the PCA is taken in the plane
            normal to it (see ``_pca_frame``); default the paper's plain PCA.

        Returns
        -------
        (4, 4) float64
            ``world_from_object``: translation = area-weighted centroid of the surface (metres);
            rotation columns = principal axes by decreasing extent, right-handed.
        """
        if mesh is None:
            mesh = self._surface_cache if self._surface_cache is not None else self.surface()
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces)
        area = np.zeros(len(verts))
        fa = np.asarray(mesh.area_faces)
        for c in range(3):
            np.add.at(area, faces[:, c], fa / 3.0)
        if area.sum() <= 0:
            raise invalid("mesh", "has no area: cannot compute a centroid pose")
        if up is not None:
            up = as_array(up, "up", (3,))
            if not np.linalg.norm(up) > 0:
                raise invalid("up", "must be a non-zero vector")
        centre, axes, _ = _pca_frame(verts, area, up)
        pose = np.eye(4)
        pose[:3, :3] = axes
        pose[:3, 3] = centre
        return pose

    # ------------------------------------------------------------------ entropy
    def conditional_entropy(self, points_c: npt.ArrayLike) -> float:
        """``H(S_c | S_t)`` in nats for the points ``S_c`` (Eq. 17-18).

        Parameters
        ----------
        points_c : (k, 3) float, metres, world frame

        Returns
        -------
        float
            ``1/2 ln((2 pi e)^k |Sigma_{S_c|S_t}|)``, noise on the diagonal; 0 for ``k = 0``.
        """
        model = self._require_fit()
        pts = _as_points("points_c", points_c, min_rows=0)
        if len(pts) == 0:
            return 0.0
        self._check_covariance_memory(len(pts), "points_c")
        return float(model.conditional_entropy(pts))

    def entropy_context(self, points_e: npt.ArrayLike) -> EntropyContext:
        """Precompute the posterior covariance of the candidate set ``S_e`` for fast subset
        entropies (:class:`EntropyContext`).

        Parameters
        ----------
        points_e : (m, 3) float, metres, world frame
            E.g. the vertices of :meth:`surface` mapped to the world frame.
        """
        model = self._require_fit()
        pts = _as_points("points_e", points_e)
        self._check_covariance_memory(len(pts), "points_e")
        return EntropyContext(model.entropy_context(pts), pts)

    # --------------------------------------------------------------- save/load
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write hyperparameters and training data to an ``.npz`` file (the fit is recomputed
        on :meth:`load`, deterministically)."""
        self._require_fit()
        prior = self._prior or {}
        np.savez(
            path,
            format_version=_FORMAT_VERSION,
            kernel=self.kernel,
            prior_mean=self.prior_mean,
            hyper=np.array([self.length_scale, self.variance, self.noise, self.exterior_margin]),
            fitted_hyper=np.array([self.length_scale_, self.variance_, self.noise_]),
            augment=self.augment,
            points_in_world=self.points_in_world,
            training_points=self.training_points,
            training_values=self.training_values,
            prior_centre=prior.get("centre", np.zeros(3)),
            prior_rotation=prior.get("rotation", np.eye(3)),
            prior_semi_axes=prior.get("semi_axes", np.ones(3)),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GPIS:
        """Read a model written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            if int(z["format_version"]) != _FORMAT_VERSION:
                raise ValueError(f"path {path!s}: unsupported format {int(z['format_version'])}")
            ls, var, noise, margin = (float(v) for v in z["hyper"])
            gp = cls(
                str(z["kernel"]),
                ls,
                var,
                noise,
                prior_mean=str(z["prior_mean"]),
                augment=bool(z["augment"]),
                exterior_margin=margin,
            )
            if gp.prior_mean != "zero":
                gp._prior = {
                    "centre": np.array(z["prior_centre"]),
                    "rotation": np.array(z["prior_rotation"]),
                    "semi_axes": np.array(z["prior_semi_axes"]),
                }
            fitted = z["fitted_hyper"] if "fitted_hyper" in z.files else z["hyper"][:3]
            gp._fit_arrays(
                np.array(z["points_in_world"]),
                np.ascontiguousarray(z["training_points"]),
                np.array(z["training_values"]),
                (float(fitted[0]), float(fitted[1]), float(fitted[2])),
            )
        return gp
