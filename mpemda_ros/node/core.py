"""
The node's one door into the planning core: :func:`plan` and the variant names.

Every call of the node into the planners goes through the one import below, so that
moving the planning entry point to another module changes one line here.
"""

from typing import Optional, Tuple

from mpemda_ros import pipeline
from mpemda_ros.problem import CancelCallback, PlanningProblem, PlanResult


def plan(problem: PlanningProblem, cancel: CancelCallback) -> PlanResult:
    """Plan ``problem`` with the variant its config names; ``cancel`` stops it early."""
    return pipeline.plan(problem, cancel=cancel)


def variant_names() -> Tuple[str, ...]:
    """Return the names the ``variant`` parameter accepts (the registered planners)."""
    return pipeline.variants()


def unknown_variant(name: str) -> Optional[str]:
    """Return None when a planner is registered as ``name``, else the reason it is not."""
    return pipeline.unknown_variant(name)
