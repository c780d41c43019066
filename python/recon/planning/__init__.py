"""Planners of the paper's Section IV.

* :func:`plan_grasp` — GPIS grasp trajectory optimisation (Algorithm 1, Eq. 1-5), ``grasp.py``.
* :class:`TransitionProblem` + :func:`get_planner` — transition planners by name
  (:data:`PLANNERS`): ``"recon-aware"`` (Algorithms 2-4, ``cem.py`` + ``cost.py`` on the SQP of
  Eq. 13-16 in ``transition.py``), ``"rotate-180"`` and ``"direct"`` (``baselines.py``).

Pure Python; the ray casting (``recon.raycast``) and the GPIS entropy (``recon.gpis``) are
only imported when a trajectory is scored.
"""

from .base import PLANNERS, GraspPlan, Planner, PlanResult, TransitionProblem, get_planner
from .baselines import BaselineSettings
from .cem import ReconAwareSettings
from .grasp import GraspConfig, plan_grasp
from .transition import TransitionSettings

__all__ = [
    "PLANNERS",
    "BaselineSettings",
    "GraspConfig",
    "GraspPlan",
    "PlanResult",
    "Planner",
    "ReconAwareSettings",
    "TransitionProblem",
    "TransitionSettings",
    "get_planner",
    "plan_grasp",
]
