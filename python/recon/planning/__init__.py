"""Planners of the paper's Section IV.

* :func:`plan_grasp` — GPIS grasp trajectory optimisation (Algorithm 1, Eq. 1-5), ``grasp.py``.
* :class:`TransitionProblem` + :func:`get_planner` — transition planners by name
  (:func:`available_planners`): ``"recon-aware"`` (Algorithms 2-4, ``cem.py`` + ``cost.py`` on
  the SQP of Eq. 13-16 in ``transition.py``), ``"rotate-180"`` and ``"direct"``
  (``baselines.py``), plus any planner registered with :func:`register_planner` or installed
  through the ``recon.planners`` entry-point group (``registry.py``).

Each module owns the settings of its step: ``GraspSettings`` ([grasp]), ``TransitionSettings``
([transition]), ``SearchSettings`` ([search]), ``CostSettings`` ([cost]), ``BaselineSettings``
([baselines]) and ``TaskSettings`` ([task]).
"""

from .base import GraspPlan, Planner, PlanResult, TaskSettings, TransitionProblem
from .baselines import BaselineSettings
from .cem import SearchSettings
from .cost import CostSettings
from .grasp import GraspSettings, plan_grasp
from .registry import (
    BUILTIN_PLANNERS,
    PlanningSettings,
    available_planners,
    get_planner,
    register_planner,
)
from .transition import TransitionSettings

__all__ = [
    "BUILTIN_PLANNERS",
    "BaselineSettings",
    "CostSettings",
    "GraspPlan",
    "GraspSettings",
    "PlanResult",
    "Planner",
    "PlanningSettings",
    "SearchSettings",
    "TaskSettings",
    "TransitionProblem",
    "TransitionSettings",
    "available_planners",
    "get_planner",
    "plan_grasp",
    "register_planner",
]
