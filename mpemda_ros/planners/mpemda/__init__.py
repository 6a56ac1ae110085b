"""
MPE-MDA: the minimum-potential point inside the deflection-limited selection range.

The six variants of Section III:

=======  ==========  =============================  ============================
variant  step        direction                      first discrete point
=======  ==========  =============================  ============================
ES1      equal l_n   forward: knee -> goal          cap of 2 psi_max/(n+1) about +X
ES2      equal l_n   backward: goal -> knee         fixed direction (0, 0, 1)
ES3      equal l_n   backward: goal -> knee         free (whole sphere)
VS1-3    variable    as ES1-3                       as ES1-3
=======  ==========  =============================  ============================

Each step takes, from the current point P_w with incoming direction u_w, the point of
minimum potential E (Eq. 7) on the selection surface {P_w + l_n v : angle(v, u_w) <=
gamma_n} (ES, Eq. 10-14) or in the union of such surfaces over the allowed n_{w+1}
(VS, Eq. 15-17). The minimum is searched over a dense, evenly spread candidate set (one
array evaluation), then refined on finer patches around the best candidate, so that
results do not hinge on the grid. The search ends when the target is within one step
(Section III), and the remaining gap is closed by a straight segment.

Beyond the paper (docs/paper_notes.md, point 5), each step:

* never picks a candidate inside the clearance, or whose segment from P_w comes closer
  than the clearance, while a free one exists; an unavoidable step into an obstacle stops
  the plan with COLLISION;
* detects circling the goal (ORBITING: no progress for one full turn of the smallest
  turning radius l_n / (2 sin(gamma_n / 2)) near the target) and stalling far from it
  (LOCAL_MINIMUM); a step cap bounds everything, and ``cancel`` is checked at every step.

The junction of a backward path with the straight feed (and the last connection of any
path) is not angle limited in the paper; the result's ``info`` says whether it lies
inside the selection range (``junction_ok``, ``final_ok``), and the honest evaluation of
the whole follow-the-leader motion decides feasibility.

With a committed prefix (``problem.committed``, online replanning) every variant plans
beyond it: "knee" above reads "junction" (``problem.junction``, the prefix's end) and +X
reads ``problem.junction_direction``; backward walks close on the junction only inside the
first point's range about it (:mod:`.walk`).

VS selection rule (docs/paper_notes.md, point 6): the greedy minimum over the union of caps
picks n = 1 at every step, so VS would collapse to ES with n = 1 (``vs_rule='greedy'``
keeps that literal rule, for comparison). The default ``'lookahead'`` looks one step ahead:
for each admissible n_{w+1} it takes that cap's minimum-potential point, then the lowest
potential reachable from there in one more (admissible, Eq. 17) step, and chooses the
n_{w+1} with the largest potential decrease per unit path length over the two steps. Short
steps win where the field bends (near obstacles), long steps in open space. Within
``LOOKAHEAD_HORIZON`` longest steps of the target it steps greedily: the two-step rate
favours short steps there, which leave a sharp, unlimited closing segment (measured: with
the look-ahead to the end, no VS1 path of the n_1 sweep met the deflection limit).
VS's ``n`` is n_1, the first step's small-link count, from which Eq. 17 recurs.

The package:

* :mod:`.field`: the potential field E of Eq. 5-8 over candidate sets;
* :mod:`.search`: the search of one step over its selection ranges (grid, refinement
  patches, clearance-checked segments and their fallback);
* :mod:`.walk`: the readable reference of the rule: a walk's loop, its step (ES, VS) and
  its end tests (stall, orbit, step cap, length budget, final connection, junction);
* :mod:`.batch`: the same rule for many walks at once (the ES walks in lock-step, the VS
  walks in rounds), sharing their ``scene.distance`` calls; it also gives AUTO's early
  stop (a ``bound``) the walks' lower bounds of max psi.

:func:`plan_mpemda_batch` runs a lone walk with :mod:`.walk` and several with :mod:`.batch`.
"""

import time
from typing import List, Optional, Sequence, Tuple

from mpemda_ros.evaluation import first_step_in_range
from mpemda_ros.planners.mpemda.batch import (
    EqualStepBatch, PSI_LOW_MARGIN_DEG, VariableStepBatch, vertex_deflections)
from mpemda_ros.planners.mpemda.field import PotentialField
from mpemda_ros.planners.mpemda.walk import LOOKAHEAD_HORIZON, run_walk
from mpemda_ros.problem import (
    assemble_path, CancelCallback, PlanningProblem, PlanResult, PlanStatus)
import numpy as np

__all__ = ['LOOKAHEAD_HORIZON', 'plan_mpemda', 'plan_mpemda_batch', 'PotentialField',
           'PSI_LOW_MARGIN_DEG', 'vertex_deflections']


def plan_mpemda(problem: PlanningProblem, variant: str, n: Optional[float] = None,
                cancel: Optional[CancelCallback] = None) -> PlanResult:
    """
    Plan with one MPE-MDA variant (no evaluation; see :func:`mpemda_ros.pipeline.plan`).

    Parameters
    ----------
    problem : PlanningProblem
        A validated problem.
    variant : str
        ES1, ES2, ES3, VS1, VS2 or VS3.
    n : float, optional
        Small links per link for ES; for VS the first step's n_1 (default
        ``problem.config.n``).
    cancel : callable, optional
        Checked at every step.

    Returns
    -------
    PlanResult
        Status of the search itself; ``path`` is the whole path (partial on failure).

    """
    return plan_mpemda_batch(problem, [(variant, n)], cancel)[0]


def plan_mpemda_batch(problem: PlanningProblem, specs: Sequence[Tuple[str, Optional[float]]],
                      cancel: Optional[CancelCallback] = None, bound=None,
                      on_end=None) -> List[PlanResult]:
    """
    Plan several (variant, n) at once: the ES ones in lockstep, then the VS ones.

    Each result equals that of :func:`plan_mpemda` for its (variant, n) (the ES walks share
    their ``scene.distance`` calls, see :class:`EqualStepBatch`, and so do the VS walks,
    see :class:`VariableStepBatch`), unless a ``bound`` abandons it.

    Parameters
    ----------
    problem : PlanningProblem
        A validated problem.
    specs : sequence of (str, float or None)
        The variants and their n (None: ``problem.config.n``).
    cancel : callable, optional
        Checked once per lockstep step of the ES walks (every unfinished one is then
        CANCELLED), and once per lockstep round of the VS walks (each unfinished one
        then ends CANCELLED at the start of its next step).
    bound : mpemda_ros.bounds.CompletionBound, optional
        Walks that cannot beat its ``best_J`` any more end NO_PATH before their next
        step, with ``info['pruned'] = True`` (AUTO's early stop).
    on_end : callable, optional
        ``on_end([(index into specs, PlanResult), ...])`` with the raw results of the walks
        that ended in a lockstep step or round, before the next one (where AUTO evaluates
        them and raises ``bound.best_J``). Its time is not part of the ``planning_ms``
        shares.

    Returns
    -------
    list of PlanResult
        In the order of ``specs``; a result's ``planning_ms`` is its share of its batch.

    """
    specs = [(variant, problem.config.n if n is None else float(n)) for variant, n in specs]
    results: List[Optional[PlanResult]] = [None] * len(specs)
    spent = [0.0]           # time inside on_end, kept out of the shares

    def report(indices, make) -> None:
        ready = []
        for w in indices.tolist():
            k, walk, forward = make(w)
            results[k] = _result(problem, specs[k][0], specs[k][1], walk, forward)
            ready.append((k, results[k]))
        if on_end is not None:
            entered = time.perf_counter()
            on_end(ready)
            spent[0] += time.perf_counter() - entered

    def alone(k) -> None:
        # A walk alone: its end tests on plain numbers and its requests answered directly
        # (the same results as in a batch: the batch tests compare the two). With a bound
        # a batch runs it, since the batches raise the walks' psi_low.
        spent[0] = 0.0
        started = time.perf_counter()
        walk, forward = run_walk(problem, specs[k][0], specs[k][1], cancel)
        report(np.zeros(1, int), lambda w: (k, walk, forward))
        results[k].planning_ms = ((time.perf_counter() - started) - spent[0]) * 1e3

    equal = [k for k, (variant, _) in enumerate(specs) if variant.startswith('ES')]
    if len(equal) == 1 and bound is None:
        alone(equal[0])
    elif equal:
        started = time.perf_counter()
        es_batch = EqualStepBatch(problem, [specs[k] for k in equal], cancel, bound)
        es_batch.run(lambda ended: report(ended, lambda w: (
            equal[w], es_batch.outcome(w), specs[equal[w]][0].endswith('1'))))
        share = ((time.perf_counter() - started) - spent[0]) * 1e3 / len(equal)
        for k in equal:
            results[k].planning_ms = share
    variable = [k for k, result in enumerate(results) if result is None]
    if len(variable) == 1 and bound is None:
        alone(variable[0])
    elif variable:
        spent[0] = 0.0
        started = time.perf_counter()
        vs_batch = VariableStepBatch(problem, [specs[k] for k in variable], cancel, bound)
        vs_batch.run(lambda ended: report(ended, lambda w: (
            variable[w], vs_batch.walks[w], vs_batch.forward[w])))
        share = ((time.perf_counter() - started) - spent[0]) * 1e3 / len(variable)
        for k in variable:
            results[k].planning_ms = share
    return results


def _result(problem: PlanningProblem, variant: str, n: float, walk, forward: bool) -> PlanResult:
    """Return the raw PlanResult of a finished walk (a Walk or a batch's WalkOutcome)."""
    planned = np.array(walk.points)
    path = assemble_path(problem, planned, forward)
    info = {
        'junction_ok': True, 'final_ok': walk.final_ok, 'forward': forward,
        'discrete_points': len(planned), 'chosen_n': list(walk.chosen_n),
    }
    if getattr(walk, 'pruned', False):
        info['pruned'] = True
    reasons = []
    if walk.status is PlanStatus.SUCCEEDED:
        if forward:
            info['final_ok'] = walk.final_ok
            if not walk.final_ok:
                reasons.append('the closing segment to the goal leaves the selection range')
        else:
            # Backward: the closing segment is the junction with the straight feed.
            info['junction_ok'] = first_step_in_range(problem, path, n)
            info['final_ok'] = True
            if not info['junction_ok']:
                reasons.append('the junction with the straight feed at the knee leaves the '
                               'selection range' if problem.committed is None else
                               'the junction with the committed prefix leaves the selection '
                               'range')
    return PlanResult(status=walk.status, reason=walk.reason or '; '.join(reasons),
                      variant=variant, n=n, path=path, steps=walk.steps, info=info)
