"""The node's one door into the planning core: :func:`plan` and the variant names.

Every call of the node into the planners goes through the one import below, so that
moving the planning entry point to another module changes one line here.
"""

from typing import Tuple

from mpemda_ros import planners as planning
from mpemda_ros.problem import CancelCallback, PlanningProblem, PlanResult


def plan(problem: PlanningProblem, cancel: CancelCallback) -> PlanResult:
    """Plan ``problem`` with the variant its config names; ``cancel`` stops it early."""
    return planning.plan(problem, cancel=cancel)


def variant_names() -> Tuple[str, ...]:
    """Return the names the ``variant`` parameter accepts (the planners and AUTO)."""
    return tuple(planning.VARIANTS)
