"""AUTO's early stop: the completion bound never lies below the J its walk ends with."""

import dataclasses

from mpemda_ros.bounds import CompletionBound
from mpemda_ros.evaluation import evaluate_path
from mpemda_ros.pipeline import _run_grid, _select, plan
from mpemda_ros.planners.mpemda import plan_mpemda_batch
from mpemda_ros.problem import PlannerConfig, PlanStatus
import numpy as np
import pytest


@pytest.fixture(scope='module')
def finished(paper_problem):
    """Every ES and VS walk of AUTO's grid run to its end (no bound), with its metrics."""
    cfg = paper_problem.config
    specs = [(v, float(n)) for v in ('ES1', 'ES2', 'ES3') for n in cfg.search.n_grid()]
    specs += [(v, float(n)) for v in ('VS1', 'VS2', 'VS3') for n in sorted(cfg.search.vs_n_set)]
    raws = plan_mpemda_batch(paper_problem, specs)
    out = []
    for raw in raws:
        if raw.status is PlanStatus.SUCCEEDED:
            out.append((raw, evaluate_path(paper_problem, raw.path, body=False)))
    return out


def planned_points(problem, raw):
    """Return the walk's discrete points in planning order (origin first)."""
    path = raw.path[1:]                     # drop the start: knee ... goal
    if not raw.info['forward']:
        path = path[::-1]                   # backward walks run goal -> knee
    return path


def test_bound_holds_at_every_step_of_every_walk(paper_problem, finished):
    """At each step, bound(travelled, remaining, min d_obs so far) >= the final J."""
    bound = CompletionBound(paper_problem)
    checked = 0
    for raw, metrics in finished:
        points = planned_points(paper_problem, raw)
        target = points[-1]
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        travelled = np.concatenate([[0.0], np.cumsum(steps)])[:-1]
        remaining = np.linalg.norm(points[:-1] - target, axis=1)
        # d_obs at the points chosen so far (none at the origin yet: inf).
        d = paper_problem.scene.distance(points[1:-1])
        min_d = np.concatenate([[np.inf], np.minimum.accumulate(d)])
        upper = bound.upper(travelled, remaining, min_d)
        assert np.all(upper >= metrics.J - 1e-12), (raw.variant, raw.n)
        checked += len(upper)
    assert checked > 300


def test_bound_edges(paper_problem):
    bound = CompletionBound(paper_problem)
    low, high = paper_problem.length_bounds
    feed = paper_problem.straight_length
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


def test_early_stop_keeps_the_winner_and_abandons_walks(paper_problem):
    """AUTO with the early stop picks the same candidate as the exhaustive evaluation."""
    cfg = paper_problem.config
    variants = ['ES1', 'ES2', 'ES3', 'VS1', 'VS2', 'VS3']
    vs = sorted(set(cfg.search.vs_n_set))
    full = _run_grid(paper_problem, variants, None, None, prune=False, vs_values=vs)
    best_full = _select(paper_problem, full, 0.0)
    auto = plan(dataclasses.replace(paper_problem, config=PlannerConfig(variant='AUTO')))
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


def test_scalar_and_array_forms_agree(paper_problem):
    bound = CompletionBound(paper_problem)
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


def test_auto_without_body_clearance_reports_the_metrics_of_its_path(paper_problem):
    """The node's configuration: the winner keeps the metrics its evaluation computed."""
    config = PlannerConfig(variant='AUTO', body_clearance=False)
    result = plan(dataclasses.replace(paper_problem, config=config))
    assert result.status is PlanStatus.SUCCEEDED
    again = evaluate_path(dataclasses.replace(paper_problem, config=config), result.path,
                          body=False)
    assert np.isnan(result.metrics.min_body_clearance) and np.isnan(again.min_body_clearance)
    for key, value in again.as_dict().items():
        if key != 'min_body_clearance':
            assert getattr(result.metrics, key) == value, key


def test_vertex_deflections_are_the_sweeps_event_samples(paper_problem, finished):
    """
    vertex_deflections equals the sweep's chord deflection at every vertex event.

    On every finished walk of the grid: the deflection of the chord pair from each vertex of
    the whole path (walked toward the goal) against the sweep's own chords at that vertex's
    path parameter, and the same pair from the walk's points (reversed for backward walks,
    walked with direction -1) to the bit; every such event lies at or below the evaluated
    max psi, so the bound's psi_low never exceeds it.
    """
    from mpemda_ros import follow, sweep
    from mpemda_ros.evaluation import arm_model
    from mpemda_ros.planners.mpemda import PSI_LOW_MARGIN_DEG, vertex_deflections
    arm = arm_model(paper_problem)
    compared = 0
    for raw, metrics in finished:
        path = raw.path
        count = len(path)
        vertices = np.arange(1, count - 1)
        ours = vertex_deflections(np.broadcast_to(path, (len(vertices),) + path.shape),
                                  vertices, np.ones(len(vertices), int),
                                  np.full(len(vertices), count - 1), arm.link_length)
        ext = follow._ExtendedPath(path, arm)
        chords = sweep._Chords(ext)
        s = ext.cum[1:-1][vertices]          # path vertex v is extended vertex v + 1
        p = chords.point(s)[1]
        s1, p1, _ = chords.follow(s, p)
        s2, p2, _ = chords.follow(s1, p1)
        theirs = np.degrees(sweep._angle(p1 - p, p2 - p1))
        fits = ~np.isnan(ours)
        # Ours fits where the sweep's pair ends before the goal; at the goal itself (an
        # exit at distance L by rounding) it may decline: a lower bound loses nothing.
        assert np.all(s2[fits] <= ext.total + 1e-12), (raw.variant, raw.n)
        assert np.all(s2[~fits] >= ext.total - 1e-6), (raw.variant, raw.n)
        np.testing.assert_allclose(ours[fits], theirs[fits], rtol=0.0, atol=1e-9)
        if metrics.max_psi_deg == metrics.max_psi_deg:          # not nan
            assert np.all(ours[fits] - PSI_LOW_MARGIN_DEG <= metrics.max_psi_deg)
        # The walk's own order: backward walks run goal -> knee, toward the goal is -1.
        points = planned_points(paper_problem, raw)
        if not raw.info['forward']:
            k = len(points)
            rev = vertex_deflections(np.broadcast_to(points, (k - 2,) + points.shape),
                                     np.arange(k - 2, 0, -1), -np.ones(k - 2, int),
                                     np.zeros(k - 2, int), arm.link_length)
            direct = vertex_deflections(np.broadcast_to(points[::-1], (k - 2,) + points.shape),
                                        np.arange(1, k - 1), np.ones(k - 2, int),
                                        np.full(k - 2, k - 1), arm.link_length)
            assert np.array_equal(np.isnan(rev), np.isnan(direct))
            np.testing.assert_allclose(rev, direct, rtol=0.0, atol=1e-12)
        compared += int(fits.sum())
    assert compared > 500


def test_psi_low_prunes_more_and_keeps_the_winner(paper_problem):
    """With the vertex events, AUTO abandons walks earlier and still picks the winner."""
    from mpemda_ros.planners.mpemda import batch
    auto_config = PlannerConfig(variant='AUTO')
    with_events = plan(dataclasses.replace(paper_problem, config=auto_config))
    original = batch.EqualStepBatch.raise_psi_low
    try:
        batch.EqualStepBatch.raise_psi_low = lambda self, walks: None
        without = plan(dataclasses.replace(paper_problem, config=auto_config))
    finally:
        batch.EqualStepBatch.raise_psi_low = original
    assert (with_events.variant, with_events.n) == (without.variant, without.n)
    assert np.array_equal(with_events.path, without.path)
    assert with_events.metrics.J == without.metrics.J
    steps = [sum(r.steps for r in result.sweep) for result in (with_events, without)]
    assert steps[0] < steps[1], steps
    # The psi_low a walk was abandoned with lies below the max psi that walk ends with when
    # run to its end (ES and VS batches, forward and backward walks).
    cfg = paper_problem.config
    full = _run_grid(paper_problem, ['ES1', 'ES2', 'ES3', 'VS1', 'VS2', 'VS3'], None, None,
                     prune=False, vs_values=sorted(set(cfg.search.vs_n_set)))
    by_spec = {(r.variant, r.n): r for r in full}
    checked = set()
    for r in with_events.sweep:
        if 'max psi >=' not in r.reason:
            continue
        low = float(r.reason.split('max psi >= ')[1].split(' deg')[0])
        twin = by_spec[(r.variant, r.n)]
        if twin.status is PlanStatus.SUCCEEDED or twin.status is PlanStatus.LIMIT_VIOLATED:
            assert twin.metrics.max_psi_deg >= low - 0.01, (r.variant, r.n, low)
            checked.add(r.variant[:2])
    assert checked == {'ES', 'VS'}, checked
