"""
The time budget of a request and AUTO's stages: MPE-MDA grid, COMPLETE, refinement.

A scene without a solution ends within its budget (the one timing property under test, with
a sanity bound generous for a loaded machine); where every walk fails AUTO finds the path
in its COMPLETE stage and a single variant through the fallback; the caller's cancel stays
CANCELLED in every stage; every feasible path returned passes the publication invariant.
"""

import math
import time

from mpemda_ros import cli, evaluation, follow, invariants, pipeline
from mpemda_ros.pipeline import plan
from mpemda_ros.problem import PlannerConfig, PlanningProblem, PlanStatus
from mpemda_ros.scene import scene_from_dict
from mpemda_ros.scene_families import constructed
import numpy as np
import pytest

#: Budgets for the scenes that need COMPLETE: its first feasible path there takes 0.1-0.7 s
#: after a grid of 0.2-0.5 s; a loaded machine may take several times that.
SOLVE_BUDGET_S = 4.0
#: The failure budget, and the slack of its sanity bound (not a benchmark).
FAIL_BUDGET_S = 0.3
SLACK_S = 0.25
FEED_STEP = 0.05


def problem_of(name, **changes):
    """Return the problem of a constructed scene with PlannerConfig changes."""
    return PlanningProblem.from_scene(scene_from_dict(constructed(name)), **changes)


def assert_publishable(problem, result):
    """Assert that a feasible result passes the publication invariant with its motion."""
    assert result.status is PlanStatus.SUCCEEDED, result.reason
    assert result.metrics.feasible
    motion = follow.compute_motion(result.path, follow.ArmModel(), problem.straight_length,
                                   feed_step=FEED_STEP)
    assert invariants.check_plan(problem, result, motion) == []
    assert 0.0 <= result.info['first_feasible_ms'] <= result.planning_ms


def timed_plan(problem, cancel=None):
    started = time.perf_counter()
    result = plan(problem, cancel)
    return result, time.perf_counter() - started


@pytest.mark.parametrize('variant', ['AUTO', 'ES3'])
def test_no_solution_fails_within_the_budget(variant):
    """The goal inside a closed shell: the grid, COMPLETE and the fallback stop in time."""
    problem = problem_of('enclosed', variant=variant, time_budget=FAIL_BUDGET_S)
    result, elapsed = timed_plan(problem)
    assert elapsed < FAIL_BUDGET_S * 1.1 + SLACK_S
    assert not result.succeeded and result.status is not PlanStatus.CANCELLED
    assert 'no feasible path' in result.reason
    assert result.info['first_feasible_ms'] is None
    if variant == 'AUTO':
        assert result.status is PlanStatus.NO_PATH
        assert result.reason.startswith('no feasible path within the budget')
    else:
        assert result.info['fallback'] is True and result.info['requested_variant'] == 'ES3'
        assert result.variant == 'ES3'


def test_auto_finds_the_path_in_its_complete_stage():
    problem = problem_of('gap', variant='AUTO', time_budget=SOLVE_BUDGET_S)
    walks = plan(problem_of('gap', variant='AUTO', complete_stage=False))
    assert not walks.succeeded
    result, elapsed = timed_plan(problem)
    assert_publishable(problem, result)
    assert result.variant == 'COMPLETE' and result.info['stage'] == 'complete'
    assert result.info['first_feasible_ms'] <= elapsed * 1e3
    assert elapsed < SOLVE_BUDGET_S * 1.1 + SLACK_S
    # The MPE-MDA candidates ran first, and none was feasible.
    assert {r.variant for r in result.sweep} == set(pipeline.variants(pipeline.MPE_MDA))
    assert not any(r.succeeded and r.metrics.feasible for r in result.sweep)


def test_a_single_variant_succeeds_through_the_fallback():
    problem = problem_of('behind', variant='ES3', time_budget=SOLVE_BUDGET_S)
    alone = plan(problem_of('behind', variant='ES3', fallback=False))
    assert not alone.succeeded and 'fallback' not in alone.info
    result, elapsed = timed_plan(problem)
    assert_publishable(problem, result)
    assert result.info['fallback'] is True and result.info['requested_variant'] == 'ES3'
    assert result.variant == 'COMPLETE' and result.info['stage'] == 'complete'
    assert elapsed < SOLVE_BUDGET_S * 1.1 + SLACK_S


def test_without_fallback_a_single_variant_is_as_it_was():
    """fallback=False: the same result as with the fallback, when the variant succeeds."""
    scene = problem_of('behind').scene
    alone = plan(PlanningProblem.from_scene(scene, variant='ES3', fallback=False))
    short = plan(PlanningProblem.from_scene(scene, variant='ES3', fallback=False,
                                            time_budget=1e-6))
    assert short.status is alone.status and short.reason == alone.reason
    assert np.array_equal(short.path, alone.path)


def test_cancel_inside_the_complete_stage_is_cancelled(monkeypatch):
    entered = []
    original = pipeline.plan_complete

    def spy(*args, **kwargs):
        entered.append(time.perf_counter())
        return original(*args, **kwargs)

    monkeypatch.setattr(pipeline, 'plan_complete', spy)
    problem = problem_of('pocket', variant='AUTO', time_budget=SOLVE_BUDGET_S)
    result, elapsed = timed_plan(problem, lambda: bool(entered))
    assert len(entered) == 1
    assert result.status is PlanStatus.CANCELLED
    assert 'cancelled by the caller' in result.reason
    assert elapsed < SOLVE_BUDGET_S


def test_a_cancel_is_not_the_budget_running_out(paper_problem):
    auto = PlanningProblem.from_scene(paper_problem.scene, variant='AUTO')
    assert plan(auto, lambda: True).status is PlanStatus.CANCELLED
    es3 = PlanningProblem.from_scene(paper_problem.scene, variant='ES3')
    assert plan(es3, lambda: True).status is PlanStatus.CANCELLED
    # A budget too short for any walk: a failure that says so, never CANCELLED.
    tiny = PlanningProblem.from_scene(paper_problem.scene, variant='AUTO', time_budget=1e-4)
    result, elapsed = timed_plan(tiny)
    assert result.status is not PlanStatus.CANCELLED
    assert result.status is PlanStatus.NO_PATH
    assert result.reason.startswith('no feasible path within the budget')
    assert elapsed < 1e-4 * 1.1 + SLACK_S
    tiny_es3 = PlanningProblem.from_scene(paper_problem.scene, variant='ES3', time_budget=1e-4)
    result = plan(tiny_es3)
    assert result.status is not PlanStatus.CANCELLED and not result.succeeded
    assert result.info['fallback'] is True and 'no time left in the budget' in result.reason


def test_auto_on_the_paper_scene_is_the_mpemda_winner(paper_problem):
    """Where a walk is feasible COMPLETE does not run: the winner is the grid's own."""
    # A budget no machine exhausts: the claim is about the stages, not the clock (with the
    # default 1 s a loaded machine could cut the grid, and the winner would differ).
    problem = PlanningProblem.from_scene(paper_problem.scene, variant='AUTO',
                                         body_clearance=False, time_budget=3600.0)
    staged = plan(problem)
    grid = plan(PlanningProblem.from_scene(paper_problem.scene, variant='AUTO',
                                           body_clearance=False, complete_stage=False,
                                           time_budget=3600.0))
    assert not staged.info['deadline_reached']
    assert staged.info['stage'] == 'mpemda' and staged.variant == grid.variant
    assert np.array_equal(staged.path, grid.path) and staged.n == grid.n
    assert_publishable(problem, staged)


def test_the_refinement_stage_keeps_the_stage_that_found_the_path(paper_problem):
    problem = PlanningProblem.from_scene(paper_problem.scene, variant='ES3', refine=True,
                                         time_budget=5.0)
    result = plan(problem)
    assert_publishable(problem, result)
    if result.info['refined']:
        assert result.info['stage'] == 'refine' and result.info['found_by'] == 'mpemda'
    else:
        assert result.info['stage'] == 'mpemda'


def test_no_refinement_without_time_left(paper_problem, monkeypatch):
    monkeypatch.setattr(pipeline, 'REFINE_RESERVE_S', 3600.0)
    problem = PlanningProblem.from_scene(paper_problem.scene, variant='ES3', refine=True)
    result = plan(problem)
    assert result.succeeded and result.info['stage'] == 'mpemda'
    assert result.info['refine_reason'] == 'not refined: the time budget is spent'
    assert result.info['refined'] is False
    # Without the fallback a single variant has no budget: the refinement runs as before.
    free = plan(PlanningProblem.from_scene(paper_problem.scene, variant='ES3', refine=True,
                                           fallback=False))
    assert free.info['refine_reason'] != 'not refined: the time budget is spent'


def test_the_refinement_keeps_its_share_after_complete():
    """With refine, COMPLETE's anytime runs leave the refinement its share of the budget."""
    problem = problem_of('behind', variant='ES3', refine=True, time_budget=SOLVE_BUDGET_S)
    result = plan(problem)
    assert_publishable(problem, result)
    assert result.info['fallback'] is True
    assert result.info['refine_reason'] != 'not refined: the time budget is spent'
    assert result.info['refine_ms'] > 0.0
    # The refinement keeps a path only when its J is not lower.
    assert result.info['J_after'] >= result.info['J_before']
    found_by = result.info['found_by'] if result.info['refined'] else result.info['stage']
    assert found_by == 'complete'


def test_the_stages_deadline_gives_the_refinement_its_reserve_once_feasible():
    clock = pipeline._Clock(0.0, 10.0, None)
    clock.reserve = 2.0
    assert clock.deadline == 10.0           # the search for a first path has the budget
    clock.first_feasible_ms = 1.0
    assert clock.deadline == 8.0
    clock.reserve = 0.0
    assert clock.deadline == 10.0


def test_complete_improve_goes_on_after_a_feasible_single_variant(paper_problem):
    """With complete_improve a feasible ES3 path is followed by AUTO's stages; higher J kept."""
    alone = plan(PlanningProblem.from_scene(paper_problem.scene, variant='ES3'))
    assert alone.succeeded and 'fallback' not in alone.info
    problem = PlanningProblem.from_scene(paper_problem.scene, variant='ES3',
                                         complete_improve=True, time_budget=2.0)
    result = plan(problem)
    assert_publishable(problem, result)
    assert result.metrics.J >= alone.metrics.J
    if result.metrics.J > alone.metrics.J:
        assert result.info['improved_from_J'] == pytest.approx(alone.metrics.J)
        assert result.info['requested_variant'] == 'ES3'
    else:
        assert np.array_equal(result.path, alone.path)
    assert result.info['stage'] in ('mpemda', 'complete')


def test_the_walks_run_again_when_complete_gives_up_early(paper_problem, monkeypatch):
    """Walks cut at their share, COMPLETE out of lattice at once: the grid's winner after all."""
    grid = plan(PlanningProblem.from_scene(paper_problem.scene, variant='AUTO',
                                           complete_stage=False, time_budget=30.0))
    monkeypatch.setattr(pipeline, 'GRID_SHARE', 1e-9)
    calls = []

    def exhausted(problem, cancel=None, deadline=None, **kwargs):
        calls.append(deadline)
        return pipeline.PlanResult(status=PlanStatus.NO_PATH, reason='exhausted',
                                   variant='COMPLETE', info={'first_feasible_ms': None})

    monkeypatch.setattr(pipeline, 'plan_complete', exhausted)
    problem = PlanningProblem.from_scene(paper_problem.scene, variant='AUTO', time_budget=30.0)
    result = plan(problem)
    assert len(calls) == 1 and result.info['grid_resumed'] is True
    assert_publishable(problem, result)
    assert result.info['stage'] == 'mpemda' and not result.info['deadline_reached']
    assert (result.variant, result.n) == (grid.variant, grid.n)
    assert np.array_equal(result.path, grid.path)


@pytest.mark.parametrize('budget', [0.0, -1.0, math.nan, math.inf, True, '1'])
def test_an_invalid_budget_is_invalid_input(paper_problem, budget):
    problem = PlanningProblem.from_scene(paper_problem.scene, variant='AUTO',
                                         time_budget=budget)
    result = plan(problem)
    assert result.status is PlanStatus.INVALID_INPUT and 'time_budget' in result.reason


@pytest.mark.parametrize('field', ['fallback', 'complete_stage', 'complete_improve'])
def test_the_flags_must_be_bools(field):
    assert PlannerConfig.from_flat(**{field: 1}).validate() == '%s must be a bool, got 1' % field
    assert PlannerConfig.from_flat(**{field: False}).validate() is None


def test_complete_improve_keeps_the_higher_J(paper_problem):
    """With complete_improve AUTO returns the better of its grid's winner and COMPLETE's."""
    grid = plan(PlanningProblem.from_scene(paper_problem.scene, variant='AUTO'))
    problem = PlanningProblem.from_scene(paper_problem.scene, variant='AUTO',
                                         complete_improve=True, time_budget=2.0)
    result = plan(problem)
    assert_publishable(problem, result)
    if grid.info['deadline_reached'] or result.info['deadline_reached']:
        pytest.skip('the budget ran out on this machine')
    assert result.metrics.J >= grid.metrics.J
    if result.variant == 'COMPLETE':
        assert result.info['stage'] == 'complete'
        assert result.info['first_feasible_ms'] <= result.info['complete_first_feasible_ms']
    else:
        assert np.array_equal(result.path, grid.path) and result.info['stage'] == 'mpemda'
        J = result.info['complete_J']
        assert J is None or J <= result.metrics.J


def test_the_candidates_skipped_as_hopeless_are_infeasible():
    """Under a budget AUTO skips the motion of candidates whose J bound is 0: all infeasible."""
    problem = problem_of('behind', variant='AUTO', complete_stage=False, time_budget=60.0,
                         body_clearance=False)
    result = plan(problem)
    skipped = [r for r in result.sweep if 'not evaluated over its motion' in r.reason]
    assert skipped
    for candidate in skipped:
        assert candidate.status in (PlanStatus.LIMIT_VIOLATED, PlanStatus.COLLISION)
        assert not evaluation.evaluate_path(problem, candidate.path).feasible


def test_the_cli_budget_reaches_the_config(capsys):
    args = cli.build_parser().parse_args(['--variant', 'AUTO', '--budget', '0.25'])
    problem = cli.make_problem(problem_of('behind').scene, 'AUTO', 1.5, args)
    assert problem.config.search.time_budget == 0.25 and problem.config.search.fallback is False
    fallback = cli.build_parser().parse_args(['--fallback'])
    assert cli.make_problem(problem.scene, 'ES3', 1.5, fallback).config.search.fallback is True
    assert cli.build_parser().parse_args([]).budget == PlannerConfig().search.time_budget
    code = cli.main(['--variant', 'AUTO', '--budget', '0', '--json'])
    assert code != 0 and 'time_budget' in capsys.readouterr().out
