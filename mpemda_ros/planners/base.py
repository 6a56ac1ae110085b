"""The planner registry.

Every planner is a function ``plan(problem, cancel) -> PlanResult`` registered by name.
"""

from typing import Callable, Dict, Optional

from mpemda_ros.problem import CancelCallback, PlanningProblem, PlanResult

PlannerFunction = Callable[[PlanningProblem, Optional[CancelCallback]], PlanResult]
_REGISTRY: Dict[str, PlannerFunction] = {}


def register(name: str) -> Callable[[PlannerFunction], PlannerFunction]:
    """Register a planner function under ``name`` (decorator)."""
    def decorator(function: PlannerFunction) -> PlannerFunction:
        _REGISTRY[name] = function
        return function
    return decorator


def registry() -> Dict[str, PlannerFunction]:
    """Return a copy of the name -> planner mapping."""
    return dict(_REGISTRY)
