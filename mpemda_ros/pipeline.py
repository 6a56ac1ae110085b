"""
The planning pipeline: the one entry point :func:`plan`, the n sweep and AUTO.

``plan(problem, cancel)`` validates the problem, runs the planner that
``problem.config.variant`` names, evaluates the path honestly
(:mod:`mpemda_ros.evaluation`), applies the J-optimal refinement when
``config.refine`` asks for it (:mod:`mpemda_ros.refine`) and returns a :class:`PlanResult`
whose status says whether the three constraints of Eq. 8 hold. It never raises for a bad
problem (INVALID_INPUT) and never hangs (step caps, ``cancel`` checked at every step).
:func:`sweep` runs one MPE-MDA variant over the n grid; AUTO (:func:`plan_auto`) runs all of
them and prunes the candidates that cannot win (the bounds of J in :mod:`mpemda_ros.bounds`);
both pick the winner with the same selection (feasible, highest J).

A request has ``config.search.time_budget`` seconds. AUTO is staged within it: the MPE-MDA grid
(stopped at the deadline, or at :data:`GRID_SHARE` of it while no candidate is feasible),
then COMPLETE (:mod:`mpemda_ros.planners.complete`, resolution-complete) only while no
candidate is feasible, then the refinement with the time left. A single variant with
``config.search.fallback`` goes on with those stages when it finds no feasible path.

The table of planners is at the end of this module: one registration line per name, in
the order of :func:`variants`. Adding a planner is its module under
``mpemda_ros/planners/`` plus one line in that table. The table lives here, not in
:mod:`mpemda_ros.planners`, because AUTO is a name of the same list but not a planner of
that layer: it is a search over the MPE-MDA planners with this module's evaluation,
pruning and selection, so the planners' layer (which this module imports) cannot name it.
Registering everything here keeps the list in one place and the layers acyclic
(test/test_architecture.py). Importing this module is what fills the registry: ask the
names through the re-exported :func:`variants`, :func:`registry` and
:func:`unknown_variant` (the mechanism is :mod:`mpemda_ros.planners.registry`).
"""

import dataclasses
import math
import time
from typing import List, Optional, Tuple

from mpemda_ros.bounds import CompletionBound, J_upper_bound, max_psi_lower_bound
from mpemda_ros.evaluation import evaluate_path, path_length, paths_min_distance
from mpemda_ros.planners import apf
from mpemda_ros.planners.complete import plan_complete
from mpemda_ros.planners.mpemda import plan_mpemda, plan_mpemda_batch
from mpemda_ros.planners.registry import (PlannerFunction, register, registry,
                                          unknown_variant, unregister, variants)
from mpemda_ros.problem import (
    CancelCallback, cut_path, PlanningProblem, PlanResult, PlanStatus, PREFIX_TOLERANCE)
from mpemda_ros.refine import refine_path, TIME_LIMIT_MS
import numpy as np

__all__ = ['APF', 'AUTO', 'COMPLETE', 'MPE_MDA', 'PRUNE_SPACING', 'cancel_requested', 'plan',
           'plan_auto', 'plan_continuation', 'register', 'registry', 'sweep',
           'unknown_variant', 'unregister', 'variants']

#: Families of the table: the MPE-MDA variants (the names that the batched walks of
#: :func:`mpemda_ros.planners.mpemda.plan_mpemda_batch` take, hence the names that
#: :func:`sweep` and AUTO run) and the APF baselines.
MPE_MDA = 'MPE-MDA'
APF = 'APF'
#: The name (and family) of AUTO: all the MPE-MDA variants over their n grids.
AUTO = 'AUTO'

#: The name (and family) of the resolution-complete lattice planner.
COMPLETE = 'COMPLETE'

#: Sampling spacing of the candidates' path clearance bounds in the pruning of AUTO.
PRUNE_SPACING = 0.1
#: AUTO evaluates a candidate only while this much of the budget is left (s) (or the
#: longest evaluation so far, if longer): the sweep of one candidate takes 2-20 ms.
EVALUATION_RESERVE_S = 0.02
#: The share of the budget left that AUTO's walks get while none of them is feasible (with
#: the COMPLETE stage; without it, or once one is feasible, they have the whole budget).
GRID_SHARE = 0.5
#: The refinement's optimisation stops this long before the deadline (s): its
#: verification (one honest evaluation) comes on top.
REFINE_RESERVE_S = 0.03


def plan(problem: PlanningProblem, cancel: Optional[CancelCallback] = None) -> PlanResult:
    """
    Plan a path for ``problem`` with the planner that its config names.

    The request has ``config.search.time_budget`` seconds. AUTO is staged within it
    (:func:`plan_auto`): the MPE-MDA grid, then the COMPLETE planner while no candidate is
    feasible, then the refinement (``config.refine``) with the time left. COMPLETE searches
    until the deadline. A single variant with ``config.search.fallback`` runs under the deadline
    too, and when it finds no feasible path AUTO's staged search goes on with the time left
    (``info['fallback']``, ``info['requested_variant']``); without the fallback it runs as
    it is (its step caps bound it). ``info['stage']`` names the stage that found a
    feasible path ('mpemda', 'apf', 'complete'; 'refine' when the refinement changed it,
    the stage of its input in ``info['found_by']``) and ``info['first_feasible_ms']`` when
    the first feasible path appeared, from the request (None when none did).

    Parameters
    ----------
    problem : PlanningProblem
        The request; ``problem.config.variant`` selects the planner (one of
        :func:`variants`).
    cancel : callable, optional
        Returns True to stop; checked at every planner step.

    Returns
    -------
    PlanResult
        With the honest metrics of the path and the wall time from the request to the
        evaluated result in ``planning_ms``.

    """
    started = time.perf_counter()
    try:
        reason = unknown_variant(problem.config.variant) or problem.validate()
    except (AttributeError, TypeError, ValueError) as error:
        reason = 'invalid problem: %s' % error
    if reason:
        return _invalid(problem, reason, started)
    config = problem.config
    variant = config.variant
    clock = _Clock(started, started + config.search.time_budget, cancel)
    staged = variant in variants(AUTO) + variants(COMPLETE)
    # A single variant without the fallback runs as it always did: no deadline.
    timed = staged or config.search.fallback
    if staged:
        result = _run_timed(problem, variant, clock)
    else:
        result = registry()[variant](problem, clock if timed else cancel)
        # The search alone (validation included), before the honest evaluation.
        result.info = dict(result.info, search_ms=(time.perf_counter() - started) * 1e3)
        result = _finish(problem, result, started, body=config.body_clearance,
                         failed_motion=True)
        _note_feasible(result, clock, _stage_of(variant))
        if timed:
            _budget_spent(result, clock)
            if not result.succeeded and result.status not in _FINAL:
                result = _fall_back(problem, result, clock)
    _apply_refinement(problem, result, cancel, clock if timed else None)
    result.planning_ms = (time.perf_counter() - started) * 1e3
    return result


def sweep(problem: PlanningProblem, variant: str, n_values: Optional[List[float]] = None,
          cancel: Optional[CancelCallback] = None) -> PlanResult:
    """
    Run one variant over an n grid and return the feasible result of highest J.

    Parameters
    ----------
    problem : PlanningProblem
        The request (its ``config.search.n_sweep`` gives the grid when ``n_values`` is None).
    variant : str
        An MPE-MDA variant (``variants(MPE_MDA)``; for VS, n is the first step's n_1).
    n_values : list of float, optional
        The grid.
    cancel : callable, optional
        Checked at every step.

    Returns
    -------
    PlanResult
        The best result, with every evaluated candidate in ``sweep``.

    """
    started = time.perf_counter()
    reason = unknown_variant(variant, MPE_MDA) or problem.validate()
    if reason:
        return _invalid(problem, reason, started)
    results = _run_grid(problem, [variant], n_values, cancel)
    best = _select(problem, results, started)
    _apply_refinement(problem, best, cancel)
    best.planning_ms = (time.perf_counter() - started) * 1e3
    return best


def plan_auto(problem: PlanningProblem, cancel: Optional[CancelCallback] = None,
              deadline: Optional[float] = None) -> PlanResult:
    """
    Run all the MPE-MDA variants, then COMPLETE while none is feasible, within a deadline.

    Stage 'mpemda': ES1-3 run over the n grid (``n_sweep``), VS1-3 with each n_1 of
    ``vs_n_set``; the candidates that cannot win are pruned (:func:`_run_grid`) and the
    walks stop at the deadline. Stage 'complete' (``config.search.complete_stage``): only when no
    candidate is feasible, :func:`mpemda_ros.planners.complete.plan_complete` searches until
    the same deadline; with ``config.search.complete_improve`` also after a feasible candidate,
    to raise J with the time left. The result is finished (evaluated), unlike a raw
    planner's: the feasible path of highest J, else a failure whose reason starts 'no
    feasible path within the budget' when the budget ran out or COMPLETE found none.

    Parameters
    ----------
    problem : PlanningProblem
        A validated request.
    cancel : callable, optional
        The caller's: True stops the search (CANCELLED).
    deadline : float, optional
        Absolute ``time.perf_counter()`` value; default now + ``config.search.time_budget``.

    """
    started = time.perf_counter()
    if deadline is None:
        deadline = started + problem.config.search.time_budget
    return _staged(problem, _Clock(started, deadline, cancel))


def _staged(problem: PlanningProblem, clock: '_Clock') -> PlanResult:
    """Run AUTO's stages 'mpemda' and 'complete' on the request's clock (see plan_auto)."""
    started = time.perf_counter()
    if problem.config.search.complete_stage:
        # While no candidate is feasible the walks get a share of the time left: COMPLETE
        # the rest (its first feasible path takes 5-40 ms on most scenes of the paper's
        # kind, while a grid without one may run for seconds).
        clock.grid_limit = started + GRID_SHARE * clock.left()
    results = _run_grid(problem, list(variants(MPE_MDA)), None, clock, prune=True,
                        vs_values=sorted(set(problem.config.search.vs_n_set)), clock=clock)
    if not clock.cancelled:
        for raw in results:
            _budget_spent(raw, clock)
    feasible = _feasible(results)
    best = _select(problem, results, started, evaluate_failure=False)
    if best.variant:
        best.info = dict(best.info, auto=True)
    # Whether the deadline stopped walks of the grid (the winner may then differ).
    best.info['deadline_reached'] = clock.expired
    if feasible or clock.cancelled:
        if feasible:
            best.info['stage'] = 'mpemda'
            best.info['first_feasible_ms'] = clock.first_feasible_ms
            if problem.config.search.complete_improve and clock.left() > 0.0:
                best = _improve(problem, best, clock)
        return best
    complete = None
    if problem.config.search.complete_stage and clock.left() > 0.0:
        complete = _run_complete(problem, clock)
        if complete.succeeded or complete.status is PlanStatus.CANCELLED:
            complete.sweep = tuple(results)
            complete.info.update(auto=True, deadline_reached=clock.expired)
            return complete
    # No feasible path: the least violating candidate, evaluated over its motion when there
    # is time for it and the motion exists (a path beyond the feed's reach has none).
    if clock.left() > EVALUATION_RESERVE_S and best.path is not None and \
            path_length(best.path) <= problem.length_bounds[1]:
        _evaluate_selected(problem, best, False)
    if complete is not None or clock.expired or clock.left() <= 0.0:
        why = 'the budget of %g s ran out' % problem.config.search.time_budget \
            if complete is None else complete.reason
        best.reason = 'no feasible path within the budget (%s); %s' % (
            why, best.reason or best.status.value)
        best.status = PlanStatus.NO_PATH
    best.info = dict(best.info, first_feasible_ms=None)
    best.planning_ms = (time.perf_counter() - started) * 1e3
    return best


def _improve(problem: PlanningProblem, best: PlanResult, clock: '_Clock') -> PlanResult:
    """
    Run COMPLETE with the time left and keep its path when its J is higher.

    The request's first feasible path stays the MPE-MDA one (``first_feasible_ms``).
    """
    complete = _run_complete(problem, clock)
    if complete.status is PlanStatus.CANCELLED:
        complete.sweep = best.sweep
        return complete
    better = complete.succeeded and complete.metrics.feasible and \
        complete.metrics.J > best.metrics.J
    best.info['complete_J'] = complete.metrics.J if complete.succeeded else None
    if not better:
        return best
    complete.sweep = best.sweep
    complete.info = dict(complete.info, auto=True, first_feasible_ms=best.info[
        'first_feasible_ms'], complete_first_feasible_ms=complete.info['first_feasible_ms'],
        deadline_reached=best.info['deadline_reached'])
    return complete


def _run_complete(problem: PlanningProblem, clock: '_Clock') -> PlanResult:
    """Run COMPLETE until the request's deadline (the caller's cancel: CANCELLED)."""
    offset = (time.perf_counter() - clock.started) * 1e3
    result = plan_complete(problem, clock.user, clock.deadline)
    first = result.info.get('first_feasible_ms')
    result.info = dict(result.info, first_feasible_ms=None if first is None else
                       first + offset)
    return result


def _plan_complete(problem: PlanningProblem, cancel: Optional[CancelCallback] = None,
                   deadline: Optional[float] = None) -> PlanResult:
    """
    Plan with COMPLETE (see mpemda_ros.planners.complete) until ``deadline``.

    The default deadline is now + ``config.search.time_budget``.
    """
    started = time.perf_counter()
    if deadline is None:
        deadline = started + problem.config.search.time_budget
    return _run_complete(problem, _Clock(started, deadline, cancel))


def _run_timed(problem: PlanningProblem, variant: str, clock: '_Clock') -> PlanResult:
    """Run AUTO or COMPLETE on the request's clock (their results come evaluated)."""
    if variant == AUTO:
        return _staged(problem, clock)
    return _run_complete(problem, clock)


def _fall_back(problem: PlanningProblem, failed: PlanResult, clock: '_Clock') -> PlanResult:
    """Go on with AUTO's staged search after a single variant found no feasible path."""
    result = _staged(problem, clock) if clock.left() > 0.0 else failed
    if not result.succeeded and result.status is not PlanStatus.CANCELLED:
        # The requested variant's own failure, with the fallback's reason.
        auto = result
        result = dataclasses.replace(failed, info=dict(failed.info))
        result.reason = '%s; fallback to AUTO: %s' % (
            failed.reason or failed.status.value,
            auto.reason if auto is not failed else 'no time left in the budget of %g s' %
            problem.config.search.time_budget)
        result.info['first_feasible_ms'] = None
    result.info = dict(result.info, fallback=True, requested_variant=failed.variant)
    return result


class _Clock:
    """
    The request's time budget and the caller's cancel callback.

    Called, it is the cancel callback of the MPE-MDA walks: True when the caller asks to
    stop (then ``cancelled``) or the walks must stop for the budget (then ``expired``), so
    that a caller's cancel stays apart from the budget running out. The walks check it
    once per step (ES) or per lockstep round (VS), with AUTO's evaluations of the walks
    that ended in between, so they stop when the next check would come past the limit at
    the pace seen so far (now + the longest interval between two checks); the limit is the
    deadline, or
    :attr:`grid_limit` while no candidate is feasible. :meth:`user` is the caller's
    callback alone (COMPLETE keeps its own deadline).
    """

    def __init__(self, started: float, deadline: float,
                 cancel: Optional[CancelCallback]) -> None:
        self.started = started
        self.deadline = deadline
        self.cancel = cancel
        self.cancelled = False
        self.expired = False
        self.first_feasible_ms: Optional[float] = None
        #: The walks' limit while no candidate is feasible (None: the deadline).
        self.grid_limit: Optional[float] = None
        self._last: Optional[float] = None
        self._longest = 0.0

    def user(self) -> bool:
        """Return whether the caller asked to stop."""
        if not self.cancelled and self.cancel is not None and self.cancel():
            self.cancelled = True
        return self.cancelled

    def __call__(self) -> bool:
        """Return whether the caller asked to stop or the walks must stop for the budget."""
        if self.user():
            return True
        now = time.perf_counter()
        if self._last is not None:
            self._longest = max(self._longest, now - self._last)
        self._last = now
        limit = self.deadline
        if self.grid_limit is not None and self.first_feasible_ms is None:
            limit = min(limit, self.grid_limit)
        if not self.expired and now + self._longest > limit:
            self.expired = True
        return self.expired

    def left(self) -> float:
        """Return the seconds left until the deadline (negative past it)."""
        return self.deadline - time.perf_counter()

    def found(self) -> None:
        """Record the first feasible path of the request."""
        if self.first_feasible_ms is None:
            self.first_feasible_ms = (time.perf_counter() - self.started) * 1e3


#: Statuses after which a request stops: no fallback.
_FINAL = (PlanStatus.CANCELLED, PlanStatus.INVALID_INPUT)


def _budget_spent(result: PlanResult, clock: _Clock) -> None:
    """Make a walk stopped by the deadline (not by the caller) a failure, not CANCELLED."""
    if result.status is PlanStatus.CANCELLED and not clock.cancelled:
        result.status = PlanStatus.NO_PATH
        result.reason = 'stopped at the time budget after %d steps' % result.steps


def _note_feasible(result: PlanResult, clock: _Clock, stage: str) -> None:
    """Record the stage and the time of a feasible single-variant result."""
    if result.succeeded and result.metrics is not None and result.metrics.feasible:
        clock.found()
        result.info = dict(result.info, stage=stage,
                           first_feasible_ms=clock.first_feasible_ms)
    else:
        result.info = dict(result.info, first_feasible_ms=None)


def _stage_of(variant: str) -> str:
    """Return the stage name of a planner: its family, as 'mpemda', 'apf', 'complete'."""
    for family, stage in ((MPE_MDA, 'mpemda'), (APF, 'apf'), (COMPLETE, 'complete')):
        if variant in variants(family):
            return stage
    return variant.lower()


def _finish(problem: PlanningProblem, result: PlanResult, started: float,
            body: bool = True, failed_motion: bool = False,
            min_d_obs: Optional[float] = None) -> PlanResult:
    """
    Evaluate a raw planner result and set its final status and timing.

    A search that failed (ORBITING, COLLISION, ...) keeps its status; its partial path gets
    the cheap metrics, and with ``failed_motion`` also the max psi of the motion along it
    (Table 4 lists it for the APF paths; sweeps skip it). A search that reached the goal is
    evaluated over the whole follow-the-leader motion and becomes LIMIT_VIOLATED (or
    COLLISION) when a constraint of Eq. 8 fails.
    """
    skip = (PlanStatus.CANCELLED, PlanStatus.INVALID_INPUT)
    if len(result.path) >= 2 and result.status not in skip:
        reached = result.status is PlanStatus.SUCCEEDED
        # A failed path longer than the feed reach (an orbit, say) has no meaningful motion.
        motion = reached or (failed_motion and
                             path_length(result.path) <= problem.length_bounds[1])
        metrics = evaluate_path(problem, result.path, body=body and reached,
                                with_motion=motion, min_d_obs=min_d_obs)
        if not reached:
            # A partial path meets nothing: it does not reach the goal.
            metrics = dataclasses.replace(metrics, J=0.0, J100=0.0, feasible=False)
        result.metrics = metrics
        if reached and not metrics.feasible:
            _mark_violation(problem, result)
    result.planning_ms = (time.perf_counter() - started) * 1e3
    return result


def _mark_violation(problem: PlanningProblem, result: PlanResult) -> None:
    """Set LIMIT_VIOLATED (COLLISION when the path touches an obstacle) with the reasons."""
    metrics = result.metrics
    failed = []
    if not metrics.psi_ok and not math.isnan(metrics.max_psi_deg):   # nan: not evaluated
        failed.append('max psi %.2f deg >= %.2f' % (
            metrics.max_psi_deg, problem.config.robot.psi_limit_deg))
    if not metrics.clearance_ok:
        failed.append('min d_obs %.3f <= %.3f' % (metrics.min_d_obs,
                                                  problem.config.robot.clearance))
    if not metrics.length_ok:
        low, high = problem.length_bounds
        failed.append('P_long %.3f outside (%.3f, %.3f)' % (metrics.P_long, low, high))
    note = result.reason
    result.status = PlanStatus.COLLISION if metrics.min_d_obs <= 0.0 else \
        PlanStatus.LIMIT_VIOLATED
    result.reason = '; '.join(failed + ([note] if note else []))


def _invalid(problem: PlanningProblem, reason: str, started: float) -> PlanResult:
    """Return the INVALID_INPUT result of a request (never raises, whatever ``problem`` is)."""
    variant = getattr(getattr(problem, 'config', None), 'variant', '')
    return PlanResult(status=PlanStatus.INVALID_INPUT, reason=reason, variant=str(variant),
                      planning_ms=(time.perf_counter() - started) * 1e3)


def _apply_refinement(problem: PlanningProblem, result: PlanResult,
                      cancel: Optional[CancelCallback], clock: Optional['_Clock'] = None
                      ) -> None:
    """
    With ``config.refine``, replace a result's path by its J-optimal refinement.

    See :mod:`mpemda_ros.refine`. Only a SUCCEEDED result is refined (the refinement needs a
    feasible input); the refined path is kept only when the same honest evaluation
    (``evaluate_path(..., body=True)``) finds it no worse, and the status follows that
    evaluation. ``info`` gains ``J_before`` and ``J_after`` (both J x 100, as Table 4
    prints them), ``refine_ms``, ``refined`` and ``refine_reason``; a refined path has
    ``info['stage'] = 'refine'`` and the stage of its input in ``info['found_by']``. With a
    ``clock`` the optimisation gets at most the time left less :data:`REFINE_RESERVE_S`
    (for its verification), and none when that is not positive.
    """
    if not problem.config.refine:
        return
    J100 = result.metrics.J100 if result.metrics is not None else 0.0
    info = {'J_before': J100, 'J_after': J100, 'refine_ms': 0.0, 'refined': False,
            'refine_reason': 'not refined: status %s' % result.status.value}
    limit_ms = TIME_LIMIT_MS if clock is None else \
        min(TIME_LIMIT_MS, (clock.left() - REFINE_RESERVE_S) * 1e3)
    if result.status is PlanStatus.SUCCEEDED and limit_ms <= 0.0:
        info['refine_reason'] = 'not refined: the time budget is spent'
    elif result.status is PlanStatus.SUCCEEDED and result.metrics is not None:
        before = result.metrics if not np.isnan(result.metrics.min_body_clearance) else None
        refined = refine_path(problem, result.path, before=before, cancel=cancel,
                              time_limit_ms=limit_ms)
        info.update(refine_ms=refined.refine_ms, refined=refined.improved,
                    refine_reason=refined.reason)
        if refined.improved:
            result.path, result.metrics = refined.path, refined.metrics
            info['J_after'] = refined.metrics.J100
            info.update(stage='refine', found_by=result.info.get('stage'))
            if not refined.metrics.feasible:
                _mark_violation(problem, result)
    result.info = dict(result.info, **info)


def _run_grid(problem: PlanningProblem, variant_names, n_values, cancel,
              prune: bool = False, vs_values=None,
              clock: Optional['_Clock'] = None) -> List[PlanResult]:
    """
    Plan every (variant, n) of the grid and evaluate the results.

    ES variants run over ``n_values`` (default: the config's n grid); VS variants over
    ``vs_values`` (their first-step n_1) when given, else over the same grid.

    With ``prune`` (AUTO), the candidates are judged as their walks end, and the best
    feasible J found so far stops the rest early (the winner is the same as without
    pruning):

    * a walk whose every completion scores J below it is abandoned before its next step
      (:class:`mpemda_ros.bounds.CompletionBound`);
    * a walk that reached its target is evaluated over its whole motion only when an upper
      bound of its J that needs no motion (max psi >= 0, the coarse path clearance), and
      then one from a subsample of the sweep (a lower bound of max psi), can beat it
      (:mod:`mpemda_ros.bounds`).

    Skipped and abandoned candidates carry the cheap metrics and ``info['pruned'] = True``.
    With a ``clock`` (AUTO's budget), a walk that reached its target is not evaluated
    either when less time is left than :data:`EVALUATION_RESERVE_S` or the longest
    evaluation so far (the deadline stays kept), and the first feasible one is recorded.
    """
    grid = problem.config.search.n_grid() if n_values is None else np.asarray(n_values, float)
    specs = [(variant, None if n is None else float(n)) for variant in variant_names
             for n in (grid if variant.startswith('ES') or vs_values is None else vs_values)]
    # Every walk of the grid runs in one batch: the ES walks in lockstep, then the VS
    # walks in lockstep rounds (each result's search_ms is its share of its batch).
    if cancel is not None and cancel():
        return [PlanResult(status=PlanStatus.CANCELLED, reason='cancelled by the caller',
                           variant=specs[0][0] if specs else '')]
    if not prune:
        raws = plan_mpemda_batch(problem, specs, cancel)
        for raw in raws:
            raw.info['search_ms'] = raw.planning_ms
        # The path clearance of every candidate in one call (the same values path by path).
        min_d = paths_min_distance(problem.scene, [raw.path for raw in raws])
        return [_finish(problem, raw, _search_start(raw), body=False, min_d_obs=d)
                for raw, d in zip(raws, min_d)]
    bound = CompletionBound(problem)
    judged = set()
    longest = [0.0]         # the longest evaluation so far (s)

    def judge(ended) -> None:
        # The walks that reached their target, best bound first. Coarse samples of all of
        # them in one call: their smallest distance is an upper bound of the fine path
        # clearance (hence of J), their Lipschitz bound a lower bound (the clearance
        # reported for a skipped candidate).
        reached = [raw for _, raw in ended if raw.status is PlanStatus.SUCCEEDED and
                   len(raw.path) >= 2 and not raw.info.get('pruned')]
        judged.update(id(raw) for raw in reached)
        if not reached:
            return
        coarse_low, coarse_high = paths_min_distance(
            problem.scene, [raw.path for raw in reached], PRUNE_SPACING, with_upper=True)
        bounds = [J_upper_bound(problem, raw.path, min_d_obs=d)
                  for raw, d in zip(reached, coarse_high)]
        for index in np.argsort(bounds)[::-1]:
            raw, upper = reached[index], bounds[index]
            if bound.best_J > 0.0 and upper > bound.best_J:
                # Second, tighter bound: max psi of a subsample of the sweep's own grid (a
                # subset of the evaluation's samples, so a lower bound of its max psi).
                upper = J_upper_bound(problem, raw.path, max_psi_lower_bound(problem, raw.path),
                                      min_d_obs=coarse_high[index])
            late = clock is not None and clock.left() < max(EVALUATION_RESERVE_S, longest[0])
            # Under a budget, a candidate that cannot be feasible is not evaluated either:
            # its motion (hundreds of ms for a path beyond the reach) only ranks failures.
            hopeless = clock is not None and upper <= 0.0
            if late or hopeless or bound.best_J > 0.0 and upper <= bound.best_J:
                raw.info['pruned'] = True
                raw.metrics = evaluate_path(problem, raw.path, with_motion=False,
                                            min_d_obs=coarse_low[index])
                if late:
                    # Unknown, not feasible: it reached its target but was never judged.
                    raw.status = PlanStatus.NO_PATH
                    raw.reason = 'not evaluated: the time budget is spent'
                elif hopeless:
                    _mark_violation(problem, raw)
                    raw.reason += '; not evaluated over its motion (J upper bound 0)'
                else:
                    raw.reason = 'not evaluated: J upper bound %.4f <= best J %.4f' % (
                        upper, bound.best_J)
                continue
            started = time.perf_counter()
            _finish(problem, raw, started, body=False)
            raw.info['eval_ms'] = raw.planning_ms
            longest[0] = max(longest[0], raw.planning_ms / 1e3)
            if raw.status is PlanStatus.SUCCEEDED:
                bound.best_J = max(bound.best_J, raw.metrics.J)
                if clock is not None:
                    clock.found()

    raws = plan_mpemda_batch(problem, specs, cancel, bound=bound, on_end=judge)
    for raw in raws:
        raw.info['search_ms'] = raw.planning_ms
    # The rest (failed, cancelled or abandoned walks): cheap metrics of the partial path.
    rest = [raw for raw in raws if id(raw) not in judged]
    coarse_low = paths_min_distance(problem.scene, [raw.path for raw in rest], PRUNE_SPACING)
    for raw, d in zip(rest, coarse_low):
        _finish(problem, raw, _search_start(raw), body=False, min_d_obs=d)
    for raw in raws:
        # Judged candidates: their share of the batch plus their own evaluation.
        if 'eval_ms' in raw.info:
            raw.planning_ms = raw.info['search_ms'] + raw.info.pop('eval_ms')
    return raws


def _search_start(raw: PlanResult) -> float:
    """Return a perf_counter origin that makes planning_ms include the search time."""
    return time.perf_counter() - raw.info.get('search_ms', 0.0) / 1e3


def _select(problem: PlanningProblem, results: List[PlanResult], started: float,
            evaluate_failure: bool = True) -> PlanResult:
    """
    Pick the feasible candidate of highest J (else the best-scoring infeasible one).

    The pick is evaluated with the whole-body clearance when the config asks for it; an
    infeasible pick only with ``evaluate_failure`` (AUTO evaluates it once COMPLETE, its
    next stage, has failed too, see :func:`_evaluate_selected`).
    """
    if cancel_requested(results):
        best = PlanResult(status=PlanStatus.CANCELLED, reason='cancelled by the caller')
        best.sweep = tuple(results)
        best.planning_ms = (time.perf_counter() - started) * 1e3
        return best
    feasible = _feasible(results)
    if feasible:
        best = max(feasible, key=lambda r: r.metrics.J)
    else:
        scored = [r for r in results if r.metrics is not None]
        if not scored:
            best = PlanResult(status=PlanStatus.NO_PATH, reason='no candidate produced a path')
        else:
            best = min(scored, key=lambda r: _violation(problem, r))
            best = dataclasses.replace(best)
            best.reason = 'no candidate meets all constraints; least violating: ' + \
                (best.reason or best.status.value)
    best = dataclasses.replace(best)
    if feasible or evaluate_failure:
        _evaluate_selected(problem, best, bool(feasible))
    best.sweep = tuple(results)
    best.planning_ms = (time.perf_counter() - started) * 1e3
    return best


def _feasible(results: List[PlanResult]) -> List[PlanResult]:
    """Return the candidates that were evaluated and meet all the constraints of Eq. 8."""
    return [r for r in results if r.status is PlanStatus.SUCCEEDED and
            not r.info.get('pruned') and r.metrics is not None and r.metrics.feasible]


def _evaluate_selected(problem: PlanningProblem, best: PlanResult, feasible: bool) -> None:
    """
    Evaluate a selected candidate with the whole-body clearance when the config asks.

    The candidates were evaluated without it; a feasible one without it already carries
    exactly these metrics.
    """
    evaluated = feasible and best.metrics is not None and not problem.config.body_clearance
    if best.path is not None and len(best.path) >= 2 and not evaluated:
        best.metrics = evaluate_path(problem, best.path, body=problem.config.body_clearance)


def cancel_requested(results: List[PlanResult]) -> bool:
    """Return whether any result in the list was cancelled."""
    return any(r.status is PlanStatus.CANCELLED for r in results)


def _violation(problem: PlanningProblem, result: PlanResult) -> float:
    """Return how far a result is from feasible (0 when feasible), for ranking failures."""
    m = result.metrics
    cfg = problem.config
    low, high = problem.length_bounds
    excess = max(0.0, m.max_psi_deg - cfg.robot.psi_limit_deg) / cfg.robot.psi_limit_deg
    excess += max(0.0, cfg.robot.clearance - m.min_d_obs) / max(cfg.robot.clearance, 1e-9)
    excess += max(0.0, m.P_long - high) / max(high - low, 1e-9)
    excess += max(0.0, low - m.P_long) / max(high - low, 1e-9)
    return excess


#: The most cuts of the current path that :func:`plan_continuation` tries: the earliest
#: arc, up to two vertices behind it, and the knee.
CONTINUATION_CUTS = 4


def plan_continuation(problem: PlanningProblem, path: np.ndarray, earliest_arc: float,
                      cancel: Optional[CancelCallback] = None) -> Tuple[PlanResult, float]:
    """
    Plan a continuation of a path the arm is moving along: keep the longest prefix possible.

    The prefix of ``path`` up to ``earliest_arc`` (where the tip will be when the new plan
    can take effect) is committed (:func:`mpemda_ros.problem.cut_path`) and the rest is
    planned anew with :func:`plan`. When no feasible continuation exists from there,
    shorter cuts are tried, back to the knee (nothing committed: the whole planned part
    free): up to two vertices of ``path`` behind ``earliest_arc``, then the knee
    (:data:`CONTINUATION_CUTS` cuts at most). Every cut gets an equal share of the time
    left of ``config.search.time_budget`` (a cut that ends early leaves its time to the
    next), so the whole call stays within the budget plus 10 %.

    Parameters
    ----------
    problem : PlanningProblem
        The request (scene, start, straight feed, the new goal, config); its own
        ``committed`` is replaced by each cut.
    path : ndarray, shape (K, 3)
        The current whole path (start, knee, ...), as ``PlanResult.path``.
    earliest_arc : float
        The arc length from ``path[0]`` up to which the path is kept if possible.
    cancel : callable, optional
        The caller's: True stops (CANCELLED).

    Returns
    -------
    (PlanResult, float)
        The result and the arc length kept, up to which the new path is the old one:
        ``earliest_arc`` (clipped to the path's length) when the continuation starts ahead
        of the tip (also when ``earliest_arc`` lies on the straight feed: nothing beyond
        the knee was committed), smaller when the arm must first retract to it,
        ``straight_length`` for a new plan from the knee. A failure (no cut has a feasible
        continuation, the budget spent, cancelled, invalid input) is a result with a
        failure status and reason, with the arc ``earliest_arc``; ``info`` lists the cuts
        tried (``continuation``: arc, status) and ``kept_arc``.

    """
    started = time.perf_counter()
    try:
        pts = np.asarray(path, float).reshape(-1, 3)
        earliest = float(earliest_arc)
        reason = problem.validate() or _path_reason(problem, pts, earliest)
    except (AttributeError, TypeError, ValueError) as error:
        reason, earliest = 'invalid continuation request: %s' % error, float('nan')
    if reason:
        return _invalid(problem, reason, started), earliest
    total = path_length(pts)
    requested = earliest
    straight = float(problem.straight_length)
    earliest = min(max(earliest, straight), total)
    cuts = _continuation_cuts(pts, earliest, straight)
    deadline = started + problem.config.search.time_budget
    tried = []
    first: Optional[PlanResult] = None
    for index, arc in enumerate(cuts):
        left = deadline - time.perf_counter()
        if left <= 0.0:
            break
        attempt = dataclasses.replace(
            problem, committed=cut_path(pts, arc, problem.straight_length),
            config=problem.config.replace(time_budget=left / (len(cuts) - index)))
        if attempt.committed is not None and \
                np.linalg.norm(attempt.junction - np.asarray(problem.goal, float)) < 1e-9:
            # The tip will be on the goal already: the kept path is the whole plan.
            result = _finish(problem, PlanResult(status=PlanStatus.SUCCEEDED,
                                                 variant=problem.config.variant, path=pts),
                             time.perf_counter(), body=problem.config.body_clearance)
        else:
            result = plan(attempt, cancel)
        tried.append({'arc': arc, 'status': result.status.value})
        if first is None:
            first = result
        if result.status is PlanStatus.CANCELLED or \
                result.succeeded and result.metrics is not None and result.metrics.feasible:
            # A cut at the knee keeps the old path up to the tip while it is on the feed.
            kept = max(min(requested, arc), 0.0) if arc <= straight else arc
            if not result.succeeded:
                kept = requested
            result.info = dict(result.info, continuation=tried,
                               kept_arc=kept if result.succeeded else None)
            result.planning_ms = (time.perf_counter() - started) * 1e3
            return result, kept
    if first is None:
        first = PlanResult(status=PlanStatus.NO_PATH, variant=problem.config.variant)
        first.reason = 'the time budget of %g s was spent' % problem.config.search.time_budget
    if first.succeeded:
        first.status = PlanStatus.NO_PATH
    first.reason = 'no feasible continuation from any cut of the path (arcs %s): %s' % (
        ', '.join('%.3f' % item['arc'] for item in tried) or 'none tried',
        first.reason or first.status.value)
    first.info = dict(first.info, continuation=tried, kept_arc=None)
    first.planning_ms = (time.perf_counter() - started) * 1e3
    return first, requested


def _path_reason(problem: PlanningProblem, path: np.ndarray, earliest: float) -> Optional[str]:
    """Return why ``path`` cannot be continued for ``problem`` (None: it can)."""
    if len(path) < 2 or not np.all(np.isfinite(path)):
        return 'the path to continue must be a finite (K, 3) array, K >= 2'
    if not math.isfinite(earliest):
        return 'earliest_arc must be a finite number, got %r' % (earliest,)
    if np.linalg.norm(path[0] - np.asarray(problem.start, float)) > 1e-9 or \
            (problem.straight_length > 0.0 and np.linalg.norm(path[1] - problem.knee) > 1e-9):
        return 'the path to continue does not begin with the start point and the knee'
    return None


def _continuation_cuts(path: np.ndarray, earliest: float, straight: float) -> List[float]:
    """
    Return the arcs that :func:`plan_continuation` cuts at, longest first.

    ``earliest``, then up to ``CONTINUATION_CUTS - 2`` vertices of the planned part behind
    it (spread evenly over them), then the knee (``straight``).
    """
    arcs = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    behind = arcs[(arcs > straight + PREFIX_TOLERANCE) & (arcs < earliest - PREFIX_TOLERANCE)]
    spare = CONTINUATION_CUTS - 2
    if len(behind) > spare:
        behind = behind[np.unique(np.round(np.linspace(0, len(behind) - 1, spare)).astype(int))]
    cuts = [earliest] + [float(a) for a in behind[::-1]]
    if earliest > straight + PREFIX_TOLERANCE:
        cuts.append(straight)
    return cuts


def _mpemda_planner(variant: str) -> PlannerFunction:
    """Return the planner of one MPE-MDA variant at the config's n (``config.n``)."""
    def planner(problem: PlanningProblem,
                cancel: Optional[CancelCallback] = None) -> PlanResult:
        return plan_mpemda(problem, variant, None, cancel)
    planner.__doc__ = 'Plan with MPE-MDA-%s (see mpemda_ros.planners.mpemda).' % variant
    return planner


# The table of planners, in the order of variants() (module docstring). A new planner: its
# module under mpemda_ros/planners/ and one line here.
register('ES1', family=MPE_MDA)(_mpemda_planner('ES1'))
register('ES2', family=MPE_MDA)(_mpemda_planner('ES2'))
register('ES3', family=MPE_MDA)(_mpemda_planner('ES3'))
register('VS1', family=MPE_MDA)(_mpemda_planner('VS1'))
register('VS2', family=MPE_MDA)(_mpemda_planner('VS2'))
register('VS3', family=MPE_MDA)(_mpemda_planner('VS3'))
register('APF1', family=APF)(apf.plan_apf1)
register('APF2', family=APF)(apf.plan_apf2)
register('APF3', family=APF)(apf.plan_apf3)
register('APF4', family=APF)(apf.plan_apf4)
register(COMPLETE, family=COMPLETE)(_plan_complete)
register(AUTO, family=AUTO)(plan_auto)
