"""
The planner registry: the one list of planners, by name and family.

Every planner is a function ``plan(problem, cancel) -> PlanResult`` registered under a
name (the ``variant`` of :class:`~mpemda_ros.problem.PlannerConfig`) and a family (e.g.
``'MPE-MDA'``: the names that the batched MPE-MDA walks take). The variant names and
families are derived from here, in registration order; nothing else lists them.

This module is the mechanism only: the table of registrations is in
:mod:`mpemda_ros.pipeline` (see its docstring for why), which re-exports these functions.
"""

import dataclasses
from typing import Callable, Dict, Optional, Tuple

from mpemda_ros.problem import CancelCallback, PlanningProblem, PlanResult

PlannerFunction = Callable[[PlanningProblem, Optional[CancelCallback]], PlanResult]


@dataclasses.dataclass(frozen=True)
class Registration:
    """One registered planner: its name, its family and its function."""

    name: str
    family: str
    function: PlannerFunction


# Insertion-ordered: registration order is the order of variants().
_REGISTRY: Dict[str, Registration] = {}


def register(name: str, family: str) -> Callable[[PlannerFunction], PlannerFunction]:
    """
    Register a planner function under ``name`` in ``family`` (decorator).

    Raises
    ------
    ValueError
        When a planner is already registered under ``name`` (unregister it first).

    """
    def decorator(function: PlannerFunction) -> PlannerFunction:
        if name in _REGISTRY:
            raise ValueError('a planner is already registered as %r' % name)
        _REGISTRY[name] = Registration(name=name, family=family, function=function)
        return function
    return decorator


def unregister(name: str) -> None:
    """Remove the planner registered under ``name`` (KeyError when there is none)."""
    del _REGISTRY[name]


def registry() -> Dict[str, PlannerFunction]:
    """Return a copy of the name -> planner mapping, in registration order."""
    return {name: entry.function for name, entry in _REGISTRY.items()}


def variants(family: Optional[str] = None) -> Tuple[str, ...]:
    """Return the registered names (of ``family`` only, when given), in registration order."""
    return tuple(name for name, entry in _REGISTRY.items()
                 if family is None or entry.family == family)


def unknown_variant(name: str, family: Optional[str] = None) -> Optional[str]:
    """Return None when a planner (of ``family``) is registered as ``name``, else the reason."""
    known = variants(family)
    if name in known:
        return None
    return 'unknown variant %r: no %splanner registered as that name (registered: %s)' % (
        name, '' if family is None else family + ' ', ' '.join(known))
