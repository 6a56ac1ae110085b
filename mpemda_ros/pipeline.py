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
import time
from typing import List, Optional

from mpemda_ros.bounds import CompletionBound, J_upper_bound, max_psi_lower_bound
from mpemda_ros.evaluation import evaluate_path, path_length, paths_min_distance
from mpemda_ros.planners import apf
from mpemda_ros.planners.mpemda import plan_mpemda, plan_mpemda_batch
from mpemda_ros.planners.registry import (PlannerFunction, register, registry,
                                          unknown_variant, unregister, variants)
from mpemda_ros.problem import CancelCallback, PlanningProblem, PlanResult, PlanStatus
from mpemda_ros.refine import refine_path
import numpy as np

__all__ = ['APF', 'AUTO', 'MPE_MDA', 'PRUNE_SPACING', 'cancel_requested', 'plan', 'plan_auto',
           'register', 'registry', 'sweep', 'unknown_variant', 'unregister', 'variants']

#: Families of the table: the MPE-MDA variants (the names that the batched walks of
#: :func:`mpemda_ros.planners.mpemda.plan_mpemda_batch` take, hence the names that
#: :func:`sweep` and AUTO run) and the APF baselines.
MPE_MDA = 'MPE-MDA'
APF = 'APF'
#: The name (and family) of AUTO: all the MPE-MDA variants over their n grids.
AUTO = 'AUTO'

#: Sampling spacing of the candidates' path clearance bounds in the pruning of AUTO.
PRUNE_SPACING = 0.1


def plan(problem: PlanningProblem, cancel: Optional[CancelCallback] = None) -> PlanResult:
    """
    Plan a path for ``problem`` with the planner that its config names.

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
    variant = problem.config.variant
    result = registry()[variant](problem, cancel)
    if variant != AUTO:
        # The search alone (validation included), before the honest evaluation.
        result.info = dict(result.info, search_ms=(time.perf_counter() - started) * 1e3)
        result = _finish(problem, result, started, body=problem.config.body_clearance,
                         failed_motion=True)
    _apply_refinement(problem, result, cancel)
    result.planning_ms = (time.perf_counter() - started) * 1e3
    return result


def sweep(problem: PlanningProblem, variant: str, n_values: Optional[List[float]] = None,
          cancel: Optional[CancelCallback] = None) -> PlanResult:
    """
    Run one variant over an n grid and return the feasible result of highest J.

    Parameters
    ----------
    problem : PlanningProblem
        The request (its ``config.n_sweep`` gives the grid when ``n_values`` is None).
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


def plan_auto(problem: PlanningProblem, cancel: Optional[CancelCallback] = None) -> PlanResult:
    """
    Run all the MPE-MDA variants and keep the feasible path of highest J.

    ES1-3 run over the n grid (``n_sweep``), VS1-3 with each n_1 of ``vs_n_set``; the
    candidates that cannot win are pruned (:func:`_run_grid`). The result is finished
    (evaluated), unlike a raw planner's.
    """
    started = time.perf_counter()
    results = _run_grid(problem, list(variants(MPE_MDA)), None, cancel, prune=True,
                        vs_values=sorted(set(problem.config.vs_n_set)))
    best = _select(problem, results, started)
    if best.variant:
        best.info = dict(best.info, auto=True)
    return best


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
    if not metrics.psi_ok:
        failed.append('max psi %.2f deg >= %.2f' % (
            metrics.max_psi_deg, problem.config.psi_limit_deg))
    if not metrics.clearance_ok:
        failed.append('min d_obs %.3f <= %.3f' % (metrics.min_d_obs, problem.config.clearance))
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
                      cancel: Optional[CancelCallback]) -> None:
    """
    With ``config.refine``, replace a result's path by its J-optimal refinement.

    See :mod:`mpemda_ros.refine`. Only a SUCCEEDED result is refined (the refinement needs a
    feasible input); the refined path is kept only when the same honest evaluation
    (``evaluate_path(..., body=True)``) finds it no worse, and the status follows that
    evaluation. ``info`` gains ``J_before`` and ``J_after`` (both J x 100, as Table 4
    prints them), ``refine_ms``, ``refined`` and ``refine_reason``.
    """
    if not problem.config.refine:
        return
    J100 = result.metrics.J100 if result.metrics is not None else 0.0
    info = {'J_before': J100, 'J_after': J100, 'refine_ms': 0.0, 'refined': False,
            'refine_reason': 'not refined: status %s' % result.status.value}
    if result.status is PlanStatus.SUCCEEDED and result.metrics is not None:
        before = result.metrics if not np.isnan(result.metrics.min_body_clearance) else None
        refined = refine_path(problem, result.path, before=before, cancel=cancel)
        info.update(refine_ms=refined.refine_ms, refined=refined.improved,
                    refine_reason=refined.reason)
        if refined.improved:
            result.path, result.metrics = refined.path, refined.metrics
            info['J_after'] = refined.metrics.J100
            if not refined.metrics.feasible:
                _mark_violation(problem, result)
    result.info = dict(result.info, **info)


def _run_grid(problem: PlanningProblem, variant_names, n_values, cancel,
              prune: bool = False, vs_values=None) -> List[PlanResult]:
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
    """
    grid = problem.config.n_grid() if n_values is None else np.asarray(n_values, float)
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
            if bound.best_J > 0.0 and upper <= bound.best_J:
                raw.info['pruned'] = True
                raw.metrics = evaluate_path(problem, raw.path, with_motion=False,
                                            min_d_obs=coarse_low[index])
                raw.reason = 'not evaluated: J upper bound %.4f <= best J %.4f' % (
                    upper, bound.best_J)
                continue
            started = time.perf_counter()
            _finish(problem, raw, started, body=False)
            raw.info['eval_ms'] = raw.planning_ms
            if raw.status is PlanStatus.SUCCEEDED:
                bound.best_J = max(bound.best_J, raw.metrics.J)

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


def _select(problem: PlanningProblem, results: List[PlanResult], started: float) -> PlanResult:
    """Pick the feasible candidate of highest J (else the best-scoring infeasible one)."""
    if cancel_requested(results):
        best = PlanResult(status=PlanStatus.CANCELLED, reason='cancelled by the caller')
        best.sweep = tuple(results)
        best.planning_ms = (time.perf_counter() - started) * 1e3
        return best
    feasible = [r for r in results if r.status is PlanStatus.SUCCEEDED and
                not r.info.get('pruned') and r.metrics is not None and r.metrics.feasible]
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
    evaluated = bool(feasible) and best.metrics is not None and \
        not problem.config.body_clearance
    if best.path is not None and len(best.path) >= 2 and not evaluated:
        # With the whole-body clearance (the candidates were evaluated without it); a
        # feasible winner without it already carries exactly these metrics.
        best.metrics = evaluate_path(problem, best.path, body=problem.config.body_clearance)
    best.sweep = tuple(results)
    best.planning_ms = (time.perf_counter() - started) * 1e3
    return best


def cancel_requested(results: List[PlanResult]) -> bool:
    """Return whether any result in the list was cancelled."""
    return any(r.status is PlanStatus.CANCELLED for r in results)


def _violation(problem: PlanningProblem, result: PlanResult) -> float:
    """Return how far a result is from feasible (0 when feasible), for ranking failures."""
    m = result.metrics
    cfg = problem.config
    low, high = problem.length_bounds
    excess = max(0.0, m.max_psi_deg - cfg.psi_limit_deg) / cfg.psi_limit_deg
    excess += max(0.0, cfg.clearance - m.min_d_obs) / max(cfg.clearance, 1e-9)
    excess += max(0.0, m.P_long - high) / max(high - low, 1e-9)
    excess += max(0.0, low - m.P_long) / max(high - low, 1e-9)
    return excess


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
register(AUTO, family=AUTO)(plan_auto)
