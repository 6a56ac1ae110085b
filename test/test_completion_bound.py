"""AUTO's early stop: the completion bound never lies below the J its walk ends with."""

import dataclasses
import os

import numpy as np
import pytest

from mpemda_ros.evaluation import CompletionBound, evaluate_path
from mpemda_ros.planners import plan, PlannerConfig, PlanningProblem, PlanStatus
from mpemda_ros.planners import _run_grid, _select
from mpemda_ros.planners.mpemda import plan_mpemda_batch
from mpemda_ros.scene import load_scene

PAPER = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config',
                     'paper_scene.yaml')


@pytest.fixture(scope='module')
def problem():
    scene = load_scene(PAPER)
    return PlanningProblem(scene=scene, start=np.asarray(scene.start, float),
                           goal=np.asarray(scene.goal, float), straight_length=7.0,
                           config=PlannerConfig())


@pytest.fixture(scope='module')
def finished(problem):
    """Every ES and VS walk of AUTO's grid run to its end (no bound), with its metrics."""
    cfg = problem.config
    specs = [(v, float(n)) for v in ('ES1', 'ES2', 'ES3') for n in cfg.n_grid()]
    specs += [(v, float(n)) for v in ('VS1', 'VS2', 'VS3') for n in sorted(cfg.vs_n_set)]
    raws = plan_mpemda_batch(problem, specs)
    out = []
    for raw in raws:
        if raw.status is PlanStatus.SUCCEEDED:
            out.append((raw, evaluate_path(problem, raw.path, body=False)))
    return out


def planned_points(problem, raw):
    """Return the walk's discrete points in planning order (origin first)."""
    path = raw.path[1:]                     # drop the start: knee ... goal
    if not raw.info['forward']:
        path = path[::-1]                   # backward walks run goal -> knee
    return path


def test_bound_holds_at_every_step_of_every_walk(problem, finished):
    """At each step, bound(travelled, remaining, min d_obs so far) >= the final J."""
    bound = CompletionBound(problem)
    checked = 0
    for raw, metrics in finished:
        points = planned_points(problem, raw)
        target = points[-1]
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        travelled = np.concatenate([[0.0], np.cumsum(steps)])[:-1]
        remaining = np.linalg.norm(points[:-1] - target, axis=1)
        # d_obs at the points chosen so far (none at the origin yet: inf).
        d = problem.scene.distance(points[1:-1])
        min_d = np.concatenate([[np.inf], np.minimum.accumulate(d)])
        upper = bound.upper(travelled, remaining, min_d)
        assert np.all(upper >= metrics.J - 1e-12), (raw.variant, raw.n)
        checked += len(upper)
    assert checked > 300


def test_bound_edges(problem):
    bound = CompletionBound(problem)
    low, high = problem.length_bounds
    feed = problem.straight_length
    # Still at most P_min long: nothing is known, the bound is infinite.
    assert np.isinf(bound.upper(np.array([0.0]), np.array([low - feed]), np.array([2.0])))[0]
    # Inside the clearance, or past the feed reach: every completion fails (J = 0).
    assert bound.upper(np.array([5.0]), np.array([10.0]), np.array([0.6]))[0] == 0.0
    assert bound.upper(np.array([high - feed]), np.array([0.0]), np.array([2.0]))[0] == 0.0
    # Monotone: a longer walk or a closer obstacle can only lower it.
    a = bound.upper(np.array([13.5, 14.0, 13.5]), np.array([0.0, 0.0, 0.0]),
                    np.array([1.0, 1.0, 0.8]))
    assert a[1] < a[0] and a[2] < a[0]
    # Nothing is hopeless while no candidate is known.
    assert not bound.hopeless(np.array([15.0]), np.array([0.0]), np.array([0.7])).any()
    bound.best_J = 0.01      # the bound there: 42.5 * 0.1^3 / 2^3 = 0.0053
    assert bound.hopeless(np.array([15.0]), np.array([0.0]), np.array([0.7])).all()


def test_early_stop_keeps_the_winner_and_abandons_walks(problem):
    """AUTO with the early stop picks the same candidate as the exhaustive evaluation."""
    cfg = problem.config
    variants = ['ES1', 'ES2', 'ES3', 'VS1', 'VS2', 'VS3']
    vs = sorted(set(cfg.vs_n_set))
    full = _run_grid(problem, variants, None, None, prune=False, vs_values=vs)
    best_full = _select(problem, full, 0.0)
    auto = plan(dataclasses.replace(problem, config=PlannerConfig(variant='AUTO')))
    assert (auto.variant, auto.n) == (best_full.variant, best_full.n)
    assert auto.metrics.J == pytest.approx(best_full.metrics.J, rel=1e-12)
    assert np.array_equal(auto.path, best_full.path)
    abandoned = [r for r in auto.sweep if r.reason.startswith('abandoned')]
    assert abandoned, 'the early stop never triggered on the paper scene'
    by_spec = {(r.variant, r.n): r for r in full}
    for r in abandoned:
        assert r.info['pruned'] and r.status is PlanStatus.NO_PATH
        # It stopped before the unbounded walk ended, and that walk could not win.
        twin = by_spec[(r.variant, r.n)]
        assert r.steps <= twin.steps
        assert twin.metrics.J <= auto.metrics.J
    # Fewer walk steps in all: what the early stop saves.
    assert sum(r.steps for r in auto.sweep) < sum(r.steps for r in full)


def test_scalar_and_array_forms_agree(problem):
    bound = CompletionBound(problem)
    rng = np.random.default_rng(7)
    travelled = rng.uniform(0.0, 20.0, 4000)
    remaining = rng.uniform(0.0, 15.0, 4000)
    min_d = np.where(rng.random(4000) < 0.05, np.inf, rng.uniform(0.0, 2.0, 4000))
    for best in (0.0, 0.05, 0.585, 3.0):
        bound.best_J = best
        arrays = bound.hopeless(travelled, remaining, min_d)
        scalars = [bound.hopeless_one(float(t), float(r), float(d))
                   for t, r, d in zip(travelled, remaining, min_d)]
        assert arrays.tolist() == scalars
        if best > 0.0:
            assert 0 < arrays.sum() < len(arrays)


def test_auto_without_body_clearance_reports_the_metrics_of_its_path(problem):
    """The node's configuration: the winner keeps the metrics its evaluation computed."""
    config = PlannerConfig(variant='AUTO', body_clearance=False)
    result = plan(dataclasses.replace(problem, config=config))
    assert result.status is PlanStatus.SUCCEEDED
    again = evaluate_path(dataclasses.replace(problem, config=config), result.path, body=False)
    assert np.isnan(result.metrics.min_body_clearance) and np.isnan(again.min_body_clearance)
    for key, value in again.as_dict().items():
        if key != 'min_body_clearance':
            assert getattr(result.metrics, key) == value, key
