"""Antipodal grasp candidates on the estimated surface S_e, for Algorithm 1's closing axes.

Algorithm 1 closes the jaws along one of the three principal axes of x_c*; an object wider
than the open jaws along every such axis (a power drill lying on its side) has no candidate,
yet a part of it (the handle) fits. This module proposes more closing axes in the manner of
the antipodal grasp sampler of Dex-Net 2.0 (Mahler et al., "Dex-Net 2.0: Deep Learning to
Plan Robust Grasps with Synthetic Point Clouds and Analytic Grasp Metrics", RSS 2017, Sec.
V-A) with the gripper-geometry checks of GPD (ten Pas et al., "Grasp Pose Detection in Point
Clouds", IJRR 2017, Sec. 4: a candidate hand pose is kept when the hand's closing region
holds object points and the hand itself does not intersect them):

1. **Pairs.** Surface vertices p_i are drawn (seeded); a partner p_j is a vertex whose
   connecting line ``d = p_j - p_i`` lies in the friction cones of both contacts, i.e.
   ``angle(d, -n_i) <= atan(mu)`` and ``angle(d, n_j) <= atan(mu)`` with the outward GPIS
   surface normals n (marching-cubes mesh normals of the posterior mean's zero level set),
   and whose separation lies between the closed and the open jaw gap.
2. **Closing region.** Along the closing axis ``x = d / |d|`` and for an approach z normal to
   it (a ring of directions, top-down first), the vertices in the fingers' slab (``|y| <=
   pad_half_width``, ``-palm_reach <= z <= finger_tip_reach`` in the gripper frame) give the
   width the jaws close to; it must fit the open jaws, and the jaw pads must touch first at
   the sampled contacts (the slab's extremes within ``contact_tolerance``). The jaws are
   centred on the slab's extent.
3. **Hand collision.** The open gripper's spheres (palm and fingers, the model the SQP
   uses) plus two spheres standing in for the wrist must keep clear of the other vertices
   and of the table; the finger tips keep ``tip_table_clearance`` above the table. Of the
   clear approaches the most downward one wins (ties: away from the robot base).
4. **Score** (a cost, lower is better; each term in [0, 1])::

       w_width * width / max_opening                     (width margin)
     + w_centroid * min(1, |g - x_c*|_perp / centroid_scale)   (distance to the centroid,
                                                         normal to the approach: torque)
     + w_clearance * (1 - min(1, clearance / clearance_scale)) (approach clearance of hand
                                                         and wrist from object and table)
     + w_variance * mean var(contacts) / max var(S_e)    (GPIS variance at the contacts:
                                                         contacts on the unseen side are
                                                         guesses)

   Candidates within ``nms_angle`` and ``nms_distance`` of a better one are dropped
   (non-maximum suppression), the best ``n_candidates`` are returned. The hand checks run
   on the pairs in the order of the approach-independent part of the score and stop after
   ``8 n_candidates`` accepted ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["WRIST_SPHERES", "AntipodalCandidate", "AntipodalSettings", "sample_antipodal"]

#: Baxter's wrist collision spheres (centres (3, 3) in the gripper frame, radii (3,), m): the
#: wrist links lie on the gripper's z axis behind the palm (``BaxterKinematics``' spheres of
#: ``right_wrist`` and ``right_lower_forearm``, seen from the gripper). The forearm beyond
#: them depends on the arm's configuration and is left to the SQP's collision constraint.
WRIST_SPHERES = (np.array([[0.0, 0.0, -0.143], [0.0, 0.0, -0.256], [0.0, 0.0, -0.372]]),
                 np.array([0.05, 0.055, 0.06]))


@dataclass(frozen=True)
class AntipodalSettings:
    """Parameters of :func:`sample_antipodal` (fields of ``GraspSettings`` feed them).

    Attributes
    ----------
    friction_coefficient : float
        mu of the friction cones, half angle ``atan(mu)``.
    n_samples : int
        Surface vertices drawn as first contacts.
    n_candidates : int
        Candidates returned (best score first).
    seed : int
        Seed of the vertex draw.
    pad_half_width : float
        Half width (m) of the finger slab normal to the closing and approach axes.
    palm_reach, finger_tip_reach : float
        Extent (m) of the finger slab behind / beyond the jaw-pad centre along the approach.
    contact_tolerance : float
        How far (m) the slab's extremes may lie outside the sampled contacts.
    tip_table_clearance : float
        Minimum height (m) of the finger tips above the table top.
    approach_steps : int
        Approach directions tried on the ring normal to the closing axis.
    w_width, w_centroid, w_clearance, w_variance : float
        Weights of the score terms (module docstring).
    centroid_scale, clearance_scale : float
        Distances (m) at which the centroid and clearance terms saturate.
    nms_angle, nms_distance : float
        Non-maximum suppression radius: closing axes within this angle (rad) and grasp
        centres within this distance (m) of a better candidate are duplicates.
    voxel : float
        The vertices are thinned to one per voxel of this edge (m) first.
    """

    friction_coefficient: float = 0.5
    n_samples: int = 200
    n_candidates: int = 3
    seed: int = 0
    pad_half_width: float = 0.008
    palm_reach: float = 0.075
    finger_tip_reach: float = 0.0185
    contact_tolerance: float = 0.004
    tip_table_clearance: float = 0.004
    approach_steps: int = 12
    w_width: float = 1.0
    w_centroid: float = 1.0
    w_clearance: float = 1.0
    w_variance: float = 1.0
    centroid_scale: float = 0.10
    clearance_scale: float = 0.02
    nms_angle: float = 0.35
    nms_distance: float = 0.02
    voxel: float = 0.004


@dataclass
class AntipodalCandidate:
    """One antipodal grasp proposal.

    Attributes
    ----------
    centre : (3,) float64, metres, world frame
        Jaw-pad midpoint at the grasp (the SQP's target instead of x_c*).
    closing_axis : (3,) float64
        Unit jaw closing direction (gripper x).
    approach : (3,) float64
        Unit approach direction (gripper z), normal to ``closing_axis``.
    width : float
        Width (m) the jaws close to.
    contacts : (2, 3) float64
        The two sampled contact points.
    cost : float
        The score (lower is better).
    terms : dict
        The unweighted score terms ``width``, ``centroid``, ``clearance``, ``variance``.
    """

    centre: np.ndarray
    closing_axis: np.ndarray
    approach: np.ndarray
    width: float
    contacts: np.ndarray
    cost: float
    terms: dict[str, float] = field(default_factory=dict)


def _pairs(verts: np.ndarray, normals: np.ndarray, seeds: np.ndarray, cos_cone: float,
           min_width: float, max_width: float) -> list[tuple[int, int]]:
    """(i, j) vertex pairs whose connecting line lies in both friction cones (step 1)."""
    out = []
    for start in range(0, len(seeds), 64):
        idx = seeds[start:start + 64]
        d = verts[None, :, :] - verts[idx, None, :]              # (b, V, 3)
        dist = np.linalg.norm(d, axis=2)
        unit = d / np.maximum(dist, 1e-12)[..., None]
        c_i = -np.einsum("bvk,bk->bv", unit, normals[idx])      # cos angle(d, -n_i)
        c_j = np.einsum("bvk,vk->bv", unit, normals)            # cos angle(d, n_j)
        ok = (dist >= min_width) & (dist <= max_width) & (c_i >= cos_cone) & (c_j >= cos_cone)
        quality = np.where(ok, np.minimum(c_i, c_j), -np.inf)
        best = np.argmax(quality, axis=1)
        for row, i in enumerate(idx):
            if np.isfinite(quality[row, best[row]]):
                out.append((int(i), int(best[row])))
    return out


def _approach_ring(axis: np.ndarray, centre: np.ndarray, steps: int) -> np.ndarray:
    """(k, 3) unit approach directions normal to ``axis``, most downward first.

    Directions coming from below the horizontal by more than ~12 degrees are dropped, and so
    are those pointing back at the robot base (the arm cannot come from there); the order is
    by ``z . down + 0.3 z . radial`` (down first, then away from the base).
    """
    helper = np.array([0.0, 0.0, -1.0]) - axis * -axis[2]
    if np.linalg.norm(helper) < 1e-6:
        helper = np.cross(axis, [1.0, 0.0, 0.0])
    b1 = helper / np.linalg.norm(helper)
    b2 = np.cross(axis, b1)
    phi = 2.0 * np.pi * np.arange(steps) / steps
    ring = np.cos(phi)[:, None] * b1 + np.sin(phi)[:, None] * b2
    radial = np.array([centre[0], centre[1], 0.0])
    radial = radial / max(np.linalg.norm(radial), 1e-9)
    down = -ring[:, 2]
    keep = (down >= -0.2) & (ring @ radial >= -0.5)
    pref = down + 0.3 * (ring @ radial)
    return ring[keep][np.argsort(-pref[keep], kind="stable")]


def _frame(axis: np.ndarray, approach: np.ndarray) -> np.ndarray:
    """(3, 3) world_from_gripper rotation with x = closing axis, z = approach."""
    return np.column_stack([axis, np.cross(approach, axis), approach])


def _closing_region(local: np.ndarray, s: AntipodalSettings,
                    contact_t: tuple[float, float]) -> tuple[float, float] | None:
    """Extent (lo, hi) along the closing axis of the vertices (in the gripper frame) the jaws
    close on, or None when the jaw pads would not touch at the sampled contacts first."""
    slab = (np.abs(local[:, 1]) <= s.pad_half_width) & (local[:, 2] >= -s.palm_reach) & (
        local[:, 2] <= s.finger_tip_reach)
    if not slab.any():
        return None
    lo, hi = float(local[slab, 0].min()), float(local[slab, 0].max())
    if lo < contact_t[0] - s.contact_tolerance or hi > contact_t[1] + s.contact_tolerance:
        return None
    return lo, hi


def _hand_clearance(points_local: np.ndarray, rot: np.ndarray, centre: np.ndarray,
                    spheres: tuple[np.ndarray, np.ndarray], top_z: float | None,
                    half_gap: float, s: AntipodalSettings) -> float:
    """Smallest clearance (m) of the hand spheres from the vertices and the table, or -inf
    when a finger tip comes closer than ``tip_table_clearance`` to the table top."""
    local, radii = spheres
    d = np.linalg.norm(points_local[None, :, :] - local[:, None, :], axis=2) - radii[:, None]
    clear = float(d.min()) if d.size else np.inf
    if top_z is not None:
        world = local @ rot.T + centre
        clear = min(clear, float(np.min(world[:, 2] - radii - top_z)))
        tips = np.array([[half_gap, 0.0, s.finger_tip_reach], [-half_gap, 0.0, s.finger_tip_reach]])
        if np.min((tips @ rot.T + centre)[:, 2]) < top_z + s.tip_table_clearance:
            return -np.inf
    return clear


def _best_approach(verts: np.ndarray, pair: np.ndarray, centre_est: np.ndarray,
                   spheres: tuple[np.ndarray, np.ndarray], top_z: float | None,
                   half_gap: float, max_width: float, s: AntipodalSettings,
                   ) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """(grasp centre, approach, width, clearance) of the first clear approach (steps 2-3)."""
    axis = pair[1] - pair[0]
    axis /= np.linalg.norm(axis)
    mid = 0.5 * (pair[0] + pair[1])
    near = verts[np.linalg.norm(verts - mid, axis=1) < 0.25]
    for z in _approach_ring(axis, centre_est, s.approach_steps):
        rot = _frame(axis, z)
        local = (near - mid) @ rot
        t = ((pair[0] - mid) @ axis, (pair[1] - mid) @ axis)
        extent = _closing_region(local, s, t)
        if extent is None or extent[1] - extent[0] > max_width:
            continue
        shift = 0.5 * (extent[0] + extent[1])
        centre = mid + shift * axis
        local[:, 0] -= shift
        # the vertices in the closing region are what the jaws grasp, not an obstacle
        inside = (np.abs(local[:, 0]) <= half_gap) & (np.abs(local[:, 1]) <= s.pad_half_width
                                                      + 0.004) & (local[:, 2] >= -s.palm_reach)
        clear = _hand_clearance(local[~inside], rot, centre, spheres, top_z, half_gap, s)
        if clear > 0.0:
            return centre, z, extent[1] - extent[0], clear
    return None


def sample_antipodal(vertices: np.ndarray, normals: np.ndarray, variance: np.ndarray | None,
                     centre_est: np.ndarray, hand_spheres: tuple[np.ndarray, np.ndarray],
                     half_gap: float, min_width: float, max_width: float,
                     top_z: float | None, settings: AntipodalSettings | None = None,
                     ) -> list[AntipodalCandidate]:
    """Antipodal grasp candidates on a surface mesh, best score first (module docstring).

    Parameters
    ----------
    vertices : (V, 3) float64, metres, world frame
        Surface vertices (the GPIS surface S_e).
    normals : (V, 3) float64
        Outward unit normals at the vertices.
    variance : (V,) float64 or None
        GPIS latent variance at the vertices (``None``: the variance term is 0).
    centre_est : (3,) float64, metres
        x_c*, the estimated centroid.
    hand_spheres : ((s, 3), (s,)) float64, metres
        Spheres bounding the open gripper in the gripper frame (``grasp._gripper_spheres``).
    half_gap : float
        Half the open jaw gap (m).
    min_width, max_width : float
        Closed and usable open jaw gap (m): the widths a candidate may close to.
    top_z : float or None
        Table top height (m); ``None`` skips the table checks.
    settings : AntipodalSettings, optional

    Returns
    -------
    list of AntipodalCandidate
        At most ``settings.n_candidates``; empty when nothing fits.
    """
    s = settings or AntipodalSettings()
    verts = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    norms = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    if len(verts) != len(norms):
        raise ValueError("invalid argument `normals`: one normal per vertex expected")
    var = np.zeros(len(verts)) if variance is None else np.asarray(variance, dtype=np.float64)
    if top_z is not None:  # the GPIS closes the unseen bottom below the table: not graspable
        keep = verts[:, 2] > top_z + 0.003
        verts, norms, var = verts[keep], norms[keep], var[keep]
    keys = np.floor(verts / s.voxel).astype(np.int64)
    pick = np.sort(np.unique(keys, axis=0, return_index=True)[1])
    verts, norms, var = verts[pick], norms[pick], var[pick]
    if len(verts) < 2 or s.n_candidates <= 0:
        return []
    rng = np.random.default_rng(s.seed)
    seeds = rng.choice(len(verts), size=min(s.n_samples, len(verts)), replace=False)
    cos_cone = float(np.cos(np.arctan(s.friction_coefficient)))
    var_max = max(float(var.max()), 1e-12)
    pairs = _pairs(verts, norms, seeds, cos_cone, min_width, max_width)
    # the approach-independent part of the score orders the (costlier) hand checks
    pre = [s.w_width * np.linalg.norm(verts[j] - verts[i]) / max_width
           + s.w_centroid * min(1.0, float(np.linalg.norm(0.5 * (verts[i] + verts[j])
                                                          - centre_est)) / s.centroid_scale)
           + s.w_variance * 0.5 * (var[i] + var[j]) / var_max for i, j in pairs]
    out: list[Any] = []
    for k in np.argsort(pre, kind="stable"):
        if len(out) >= 8 * s.n_candidates:
            break
        i, j = pairs[k]
        found = _best_approach(verts, verts[[i, j]], centre_est, hand_spheres, top_z,
                               half_gap, max_width, s)
        if found is None:
            continue
        centre, z, width, clear = found
        off = centre - centre_est
        terms = {"width": width / max_width,
                 "centroid": min(1.0, float(np.linalg.norm(off - (off @ z) * z))
                                 / s.centroid_scale),
                 "clearance": 1.0 - min(1.0, clear / s.clearance_scale),
                 "variance": 0.5 * float(var[i] + var[j]) / var_max}
        cost = (s.w_width * terms["width"] + s.w_centroid * terms["centroid"]
                + s.w_clearance * terms["clearance"] + s.w_variance * terms["variance"])
        axis = (verts[j] - verts[i]) / np.linalg.norm(verts[j] - verts[i])
        out.append(AntipodalCandidate(centre, axis, z, width, verts[[i, j]].copy(), cost, terms))
    out.sort(key=lambda c: c.cost)
    return suppress_duplicates(out, s.nms_angle, s.nms_distance)[:s.n_candidates]


def suppress_duplicates(candidates: list[AntipodalCandidate], angle: float,
                        distance: float) -> list[AntipodalCandidate]:
    """Keep candidates (sorted best first) not within ``angle`` (rad, closing axes, either
    sign) and ``distance`` (m, centres) of a better kept one."""
    kept: list[AntipodalCandidate] = []
    cos_a = np.cos(angle)
    for c in candidates:
        if not any(abs(c.closing_axis @ k.closing_axis) >= cos_a
                   and np.linalg.norm(c.centre - k.centre) <= distance for k in kept):
            kept.append(c)
    return kept
