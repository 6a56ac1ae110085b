"""
The node's one door into the planning core: plan, plan_continuation, the variant names.

Every call of the node into the planners goes through the one import below, so that
moving the planning entry point to another module changes one line here.
"""

from typing import Optional, Tuple

from mpemda_ros import pipeline
from mpemda_ros.problem import CancelCallback, PlanningProblem, PlanResult
import numpy as np


def plan(problem: PlanningProblem, cancel: CancelCallback) -> PlanResult:
    """Plan ``problem`` with the variant its config names; ``cancel`` stops it early."""
    return pipeline.plan(problem, cancel=cancel)


def plan_continuation(problem: PlanningProblem, path: np.ndarray, earliest_arc: float,
                      cancel: Optional[CancelCallback] = None) -> Tuple[PlanResult, float]:
    """
    Replan on a moving arm: keep the longest prefix of ``path`` up to ``earliest_arc``.

    :func:`mpemda_ros.pipeline.plan_continuation`: returns the result and the arc length
    kept (smaller than ``earliest_arc`` when the arm must first retract to it).
    """
    return pipeline.plan_continuation(problem, path, earliest_arc, cancel=cancel)


def variant_names() -> Tuple[str, ...]:
    """Return the names the ``variant`` parameter accepts (the registered planners)."""
    return pipeline.variants()


def unknown_variant(name: str) -> Optional[str]:
    """Return None when a planner is registered as ``name``, else the reason it is not."""
    return pipeline.unknown_variant(name)
