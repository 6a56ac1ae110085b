"""
Planning beyond a committed prefix: every planner continues a path the arm moves along.

The truths are independent of the planners: the prefix rows as cut from the old path, the
first point's selection range recomputed from Eq. 9-14 (2 psi_max / (n + 1) about the last
prefix segment's direction, from the path's own rows), the publish-time invariant, the
follow-the-leader motion of the old path (the chord model: while the tip is on the prefix
the arm cannot tell the two paths apart), arc lengths summed by hand and brute-force
completions for the bounds.
"""

import dataclasses
import json
import math

from mpemda_ros import cli, follow, invariants, scene_families
from mpemda_ros.bounds import CompletionBound, J_upper_bound, max_psi_lower_bound
from mpemda_ros.evaluation import evaluate_path, path_length
from mpemda_ros.node import core
from mpemda_ros.pipeline import (
    _run_grid, COMPLETE, MPE_MDA, plan, plan_continuation, variants)
from mpemda_ros.planners.mpemda import plan_mpemda, plan_mpemda_batch
from mpemda_ros.problem import cut_path, PlanningProblem, PlanStatus
from mpemda_ros.refine import refine_path
from mpemda_ros.scene import scene_from_dict
import numpy as np
import pytest
import yaml

#: The time budget of the continuation plans here (s): COMPLETE searches until it.
BUDGET = 0.4
#: Scenes of the families besides the paper's: (family, seed).
FAMILY_SCENES = (('paper', 1), ('clutter', 2))
#: Where the old paths are cut: fractions of their planned part.
CUT_FRACTIONS = (0.2, 0.55)


def _arcs(path):
    """Return the arc length at every vertex of a polyline, from its first point."""
    steps = [math.dist(a, b) for a, b in zip(path[:-1], path[1:])]
    return np.concatenate([[0.0], np.cumsum(steps)])


def _on_polyline(point, path):
    """Return the distance of a point from a polyline (brute force over its segments)."""
    best = math.inf
    for a, b in zip(path[:-1], path[1:]):
        ab = b - a
        t = 0.0 if ab @ ab == 0.0 else min(max(float((point - a) @ ab / (ab @ ab)), 0.0), 1.0)
        best = min(best, float(np.linalg.norm(a + t * ab - point)))
    return best


def _first_range_deg(psi_max_deg, n):
    """Return the half-angle of the first point's range, 2 psi_max / (n + 1) (Eq. 9-14)."""
    return 2.0 * psi_max_deg / (n + 1.0)


def _angle_deg(u, v):
    """Return the angle between two vectors in degrees."""
    cosine = float(u @ v) / (np.linalg.norm(u) * np.linalg.norm(v))
    return math.degrees(math.acos(min(max(cosine, -1.0), 1.0)))


def _scenes(paper_scene):
    scenes = [('paper scene', paper_scene)]
    for family, seed in FAMILY_SCENES:
        scenes.append(('%s %d' % (family, seed),
                       scene_from_dict(scene_families.generate(family, seed))))
    return scenes


@pytest.fixture(scope='module')
def continuations(paper_scene):
    """Return (name, base problem, old path, arc) of every scene and cut."""
    cases = []
    for name, scene in _scenes(paper_scene):
        base = PlanningProblem.from_scene(scene, variant='AUTO', body_clearance=False,
                                          time_budget=2.0)
        old = plan(base)
        assert old.succeeded, (name, old.reason)
        planned = path_length(old.path) - base.straight_length
        for fraction in CUT_FRACTIONS:
            cases.append((name, base, old.path, base.straight_length + fraction * planned))
    return cases


@pytest.fixture(scope='module')
def planned(continuations):
    """Return (problem, old path, arc, result) of every variant on every continuation."""
    runs = []
    for name, base, old, arc in continuations:
        problem = base.continuing(old, arc)
        assert problem.committed is not None
        for variant in variants():
            config = problem.config.replace(variant=variant, fallback=False,
                                            time_budget=BUDGET)
            request = dataclasses.replace(problem, config=config)
            runs.append((name, request, old, arc, plan(request)))
    return runs


def test_cut_path_round_trip(paper_problem):
    path = np.array([[0.0, 0.0, 0.0], [7.0, 0.0, 0.0], [9.0, 1.0, 0.0], [10.0, 1.0, 2.0],
                     [13.0, 0.0, 1.0], [20.0, 0.5, 0.5]])
    arcs = _arcs(path)
    rng = np.random.default_rng(5)
    for s in np.concatenate([rng.uniform(7.0, arcs[-1], 40), arcs[2:-1]]):
        rows = cut_path(path, s)
        # The arc length of knee -> rows is s minus the feed; every row lies on the path,
        # the rows before the last are the path's vertices before s, in order.
        assert 7.0 + path_length(np.vstack([path[1], rows])) == pytest.approx(s, abs=1e-9)
        assert max(_on_polyline(row, path) for row in rows) < 1e-12
        inner = [k for k in range(2, len(path)) if arcs[k] < s - 1e-9]
        assert np.array_equal(rows[:-1], path[inner])
        assert np.all(np.linalg.norm(np.diff(np.vstack([path[1], rows]), axis=0), axis=1) > 0)
    assert cut_path(path, 7.0) is None and cut_path(path, 3.0) is None
    assert np.array_equal(cut_path(path, arcs[-1] + 5.0)[-1], path[-1])
    assert np.array_equal(cut_path(path, arcs[3])[-1], path[3])     # on a vertex: that vertex
    problem = paper_problem.continuing(path, 12.0)
    assert np.array_equal(problem.committed, cut_path(path, 12.0))
    assert paper_problem.continuing(path, 6.0).committed is None


def test_problem_properties_with_and_without_a_prefix(paper_problem):
    plain = paper_problem
    assert np.array_equal(plain.junction, [7.0, 0.0, 0.0])
    assert np.array_equal(plain.junction_direction, [1.0, 0.0, 0.0])
    assert np.array_equal(plain.prefix, [[0.0, 0.0, 0.0], [7.0, 0.0, 0.0]])
    assert plain.prefix_length == 7.0 and plain.committed_length == 0.0
    committed = np.array([[8.0, 1.0, 0.0], [8.0, 1.0, 1.0]])
    problem = dataclasses.replace(plain, committed=committed)
    assert problem.validate() is None
    assert np.array_equal(problem.junction, committed[-1])
    assert np.allclose(problem.junction_direction, [0.0, 0.0, 1.0], atol=1e-15)
    assert np.array_equal(problem.prefix, np.vstack([[0.0, 0.0, 0.0], [7.0, 0.0, 0.0],
                                                     committed]))
    assert problem.prefix_length == pytest.approx(7.0 + math.sqrt(2.0) + 1.0, abs=1e-12)
    for bad in (np.zeros((0, 3)), np.zeros((2, 2)), np.array([[8.0, np.nan, 0.0]]),
                np.array([[8.0, 0.0, 0.0], [8.0, 0.0, 0.0]]), np.array([[7.0, 0.0, 0.0]]),
                np.array([[8.0, 0.0, 0.0], np.asarray(plain.goal)])):
        assert dataclasses.replace(plain, committed=bad).validate(), bad


def test_every_path_begins_with_the_prefix_and_keeps_the_first_range(planned):
    seen = dict.fromkeys(variants(), 0)
    for name, problem, old, arc, result in planned:
        fixed = np.vstack([problem.start, problem.knee, cut_path(old, arc)])
        if len(result.path) or result.succeeded:
            # A path, even a partial one (COMPLETE's failures have none).
            assert len(result.path) >= len(fixed), (name, result.variant, result.reason)
            assert np.array_equal(result.path[:len(fixed)], fixed), (name, result.variant)
        if not (result.succeeded and result.metrics.feasible):
            continue
        variant = problem.config.variant
        seen[variant] += 1
        # The cone of the first discrete point about the last prefix segment (Eq. 9-14),
        # for the winner's own n (VS: n_1), n = 1 for the planners without one.
        n = result.n if variant in variants(MPE_MDA) or variant == 'AUTO' else 1.0
        incoming = fixed[-1] - fixed[-2]
        first = result.path[len(fixed)] - fixed[-1]
        psi_max = problem.config.robot.psi_max_deg
        assert _angle_deg(incoming, first) <= _first_range_deg(psi_max, n) + 1e-6, \
            (name, variant, n)
    # Every family of planners continues some of these paths feasibly.
    assert all(seen[v] for v in ('ES1', 'ES3', 'VS1', 'VS3', 'AUTO', COMPLETE)), seen


def test_feasible_continuations_pass_the_invariant_and_keep_the_motion(planned):
    checked = 0
    for name, problem, old, arc, result in planned:
        if not (result.succeeded and result.metrics.feasible):
            continue
        arm = follow.ArmModel(num_links=problem.config.robot.num_links,
                              link_length=problem.config.robot.link_length)
        motion = follow.compute_motion(result.path, arm, problem.straight_length,
                                       scene=problem.scene)
        assert invariants.check_plan(problem, result, motion) == [], (name, result.variant)
        # While the tip is on the committed prefix (its arc position, the tip's path
        # parameter less the N L behind the start, <= arc) both paths give one motion.
        old_motion = follow.compute_motion(old, arm, problem.straight_length)
        for reference, other in ((old_motion, result.path), (motion, old)):
            tip_arc = reference.params[:, -1] - arm.arm_length
            feeds = reference.feeds[tip_arc <= arc]
            assert len(feeds) > 10
            joints = follow.joint_positions(other, feeds, arm)
            assert np.max(np.abs(joints - reference.joints[tip_arc <= arc])) < 1e-12
        checked += 1
    assert checked >= 10


def test_invariant_rejects_a_path_without_the_prefix(planned):
    name, problem, old, arc, result = next(r for r in planned if r[4].succeeded and
                                           r[4].metrics.feasible)
    motion = follow.compute_motion(result.path, follow.ArmModel(), problem.straight_length)
    moved = result.path.copy()
    moved[len(problem.prefix) - 1] += np.array([0.0, 0.01, 0.0])
    found = invariants.check_plan(problem, dataclasses.replace(result, path=moved), motion)
    assert any('committed prefix' in v for v in found)


def test_bounds_stay_bounds_with_a_prefix(planned):
    checked = 0
    for name, problem, old, arc, result in planned:
        if not (result.succeeded and result.metrics.feasible):
            continue
        metrics = evaluate_path(problem, result.path)
        assert J_upper_bound(problem, result.path) >= metrics.J
        assert max_psi_lower_bound(problem, result.path) <= metrics.max_psi_deg + 1e-9
        # Every partial walk along the planned part: the completion bound is at least the
        # J of this completion of it.
        bound = CompletionBound(problem)
        start = len(problem.prefix) - 1
        planned_part = result.path[start:]
        distances = problem.scene.distance(planned_part)
        for k in range(1, len(planned_part) - 1):
            travelled = path_length(planned_part[:k + 1])
            remaining = float(np.linalg.norm(planned_part[-1] - planned_part[k]))
            upper = bound.upper(np.array([travelled]), np.array([remaining]),
                                np.array([distances[1:k + 1].min()]))[0]
            assert upper >= metrics.J * (1.0 - 1e-12)
        assert metrics.P_long == pytest.approx(problem.prefix_length +
                                               path_length(planned_part), abs=1e-9)
        checked += 1
    assert checked


def test_refinement_moves_only_planned_points(planned):
    name, problem, old, arc, result = max(
        (r for r in planned if r[4].succeeded and r[4].metrics.feasible and
         r[1].config.variant in ('ES3', 'VS3')), key=lambda r: r[4].metrics.J)
    refined = refine_path(problem, result.path, time_limit_ms=2000.0)
    fixed = problem.prefix
    assert np.array_equal(refined.path[:len(fixed)], fixed)
    if refined.improved:
        assert refined.metrics.J >= result.metrics.J
        first = refined.path[len(fixed)] - fixed[-1]
        limit = _first_range_deg(problem.config.robot.psi_max_deg, 1.0)
        assert _angle_deg(fixed[-1] - fixed[-2], first) <= limit + 1e-6
    moved = result.path.copy()
    moved[len(fixed) - 2] += 0.1
    kept = refine_path(problem, moved, before=result.metrics)
    assert not kept.improved and 'committed prefix' in kept.reason


def test_plan_continuation_keeps_the_earliest_arc(continuations):
    for name, base, old, arc in continuations[:3]:
        result, kept = core.plan_continuation(base, old, arc)
        assert result.succeeded and result.metrics.feasible, (name, result.reason)
        assert kept == arc
        fixed = np.vstack([base.start, base.knee, cut_path(old, arc)])
        assert np.array_equal(result.path[:len(fixed)], fixed)
    # The tip still on the straight feed: nothing is committed.
    name, base, old, arc = continuations[0]
    result, kept = plan_continuation(base, old, 3.0)
    assert result.succeeded and kept == 3.0
    assert np.array_equal(result.path[:2], old[:2])


def _wall_problem(**config):
    """Return a problem whose wall lies 1.5 ahead of the old path's straight run."""
    scene = scene_from_dict({'start': [0.0, 0.0, 0.0], 'straight_length': 7.0,
                             'goal': [12.0, 4.0, 0.0],
                             'walls': [{'point': [14.0, 0.0, 0.0], 'normal': [-1.0, 0.0, 0.0]}],
                             'obstacles': []})
    return PlanningProblem.from_scene(scene, body_clearance=False, **config)


def test_plan_continuation_retracts_when_the_prefix_runs_into_a_wall():
    # Cut at 12.5 the prefix heads along +X 1.5 before a wall: with the clearance 0.6 the
    # arm has 0.9 to turn, far below the smallest turning radius L / (2 sin(psi_max / 2))
    # = 2.92 of the selection ranges, so no continuation exists from there.
    problem = _wall_problem(variant='AUTO', time_budget=2.0)
    old = np.array([[0.0, 0.0, 0.0], [7.0, 0.0, 0.0], [9.0, 0.0, 0.0], [13.0, 0.0, 0.0]])
    turning = 2.0 / (2.0 * math.sin(math.radians(40.0) / 2.0))
    assert 14.0 - 12.5 - 0.6 < turning
    stuck = plan(problem.continuing(old, 12.5))
    assert not stuck.succeeded
    result, kept = plan_continuation(problem, old, 12.5)
    assert result.succeeded and result.metrics.feasible, result.reason
    assert kept in (9.0, 7.0)
    fixed = problem.continuing(old, kept).prefix
    assert np.array_equal(result.path[:len(fixed)], fixed)
    assert [c['arc'] for c in result.info['continuation']][0] == 12.5
    assert result.planning_ms <= 3.0 * 1.1 * 2.0e3


def test_plan_continuation_fails_within_the_budget_when_no_cut_works():
    scene = scene_from_dict(scene_families.constructed('enclosed'))
    problem = PlanningProblem.from_scene(scene, variant='AUTO', body_clearance=False,
                                         time_budget=0.5)
    old = np.array([[0.0, 0.0, 0.0], [7.0, 0.0, 0.0], [10.0, 0.0, 0.0], [15.0, 0.0, 0.0]])
    result, kept = plan_continuation(problem, old, 12.0)
    assert not result.succeeded and result.status is not PlanStatus.CANCELLED
    assert result.reason.startswith('no feasible continuation')
    assert kept == 12.0 and result.info['kept_arc'] is None
    assert len(result.info['continuation']) >= 1
    assert result.planning_ms <= 3.0 * 1.1 * 0.5e3


def test_plan_continuation_is_cancelled_and_checks_its_input():
    problem = _wall_problem(variant='AUTO', time_budget=2.0)
    old = np.array([[0.0, 0.0, 0.0], [7.0, 0.0, 0.0], [9.0, 0.0, 0.0], [13.0, 0.0, 0.0]])
    result, kept = plan_continuation(problem, old, 12.5, cancel=lambda: True)
    assert result.status is PlanStatus.CANCELLED and kept == 12.5
    calls = []

    def later():
        calls.append(1)
        return len(calls) > 20
    result, _ = plan_continuation(problem, old, 12.5, cancel=later)
    assert result.status is PlanStatus.CANCELLED
    assert result.info['continuation'][-1]['status'] == 'CANCELLED'
    for bad_path, bad_arc in ((old[:1], 10.0), (old + 1.0, 10.0), (old, float('nan'))):
        result, _ = plan_continuation(problem, bad_path, bad_arc)
        assert result.status is PlanStatus.INVALID_INPUT


def test_cli_plans_a_continuation(tmp_path, capsys):
    assert cli.main(['--json']) == 0
    old_file = tmp_path / 'old.json'
    old_file.write_text(capsys.readouterr().out, encoding='utf-8')
    old = np.array(json.loads(old_file.read_text(encoding='utf-8'))['path'])
    assert cli.main(['--prefix', str(old_file), '--prefix-arc', '12', '--json']) in (0, 1)
    cut = json.loads(capsys.readouterr().out)
    rows = cut_path(old, 12.0)
    fixed = np.vstack([old[:2], rows])
    assert np.array_equal(np.array(cut['path'])[:len(fixed)], fixed)
    assert cut['prefix_length'] == pytest.approx(12.0, abs=1e-9)
    # The same prefix as committed points: the same plan.
    committed_file = tmp_path / 'committed.yaml'
    committed_file.write_text(yaml.safe_dump({'committed': rows.tolist()}), encoding='utf-8')
    assert cli.main(['--prefix', str(committed_file), '--json']) in (0, 1)
    assert json.loads(capsys.readouterr().out)['path'] == cut['path']
    for argv in (['--prefix', str(old_file)], ['--prefix-arc', '12'],
                 ['--prefix', str(committed_file), '--prefix-arc', '12'],
                 ['--prefix', str(tmp_path / 'missing.yaml')]):
        assert cli.main(argv) == 2, argv
        assert capsys.readouterr().err.startswith('mpemda-plan: ')


@pytest.mark.parametrize('connection', ['paper', 'in_range', 'endgame'])
def test_batched_walks_equal_single_walks_with_a_prefix(continuations, connection):
    # The batches are an optimization of the walk's rule: with a prefix too, every walk of
    # a batch is the walk run alone, to the bit.
    name, base, old, arc = continuations[1]
    problem = base.continuing(old, arc)
    problem = dataclasses.replace(problem, config=problem.config.replace(
        final_connection=connection))
    specs = [(v, n) for v in ('ES1', 'ES2', 'ES3') for n in (1.0, 1.6, 2.5)]
    specs += [(v, n) for v in ('VS1', 'VS2', 'VS3') for n in (1.0, 2.0)]
    batched = plan_mpemda_batch(problem, specs)
    for (variant, n), result in zip(specs, batched):
        single = plan_mpemda(problem, variant, n)
        assert (result.status, result.reason, result.steps) == \
            (single.status, single.reason, single.steps), (variant, n)
        assert np.array_equal(result.path, single.path), (variant, n)
        assert result.info['junction_ok'] == single.info['junction_ok']
        if single.succeeded and not single.info['forward']:
            # Backward walks close on the junction only inside its range.
            assert single.info['junction_ok'], (variant, n)


def test_auto_prunes_to_the_same_winner_with_a_prefix(continuations):
    name, base, old, arc = continuations[0]
    problem = dataclasses.replace(base.continuing(old, arc), config=base.config.replace(
        complete_stage=False, fallback=False, time_budget=3600.0))
    names = list(variants(MPE_MDA))
    vs = sorted(set(problem.config.search.vs_n_set))
    full = _run_grid(problem, names, None, None, prune=False, vs_values=vs)
    best = max((r for r in full if r.succeeded and r.metrics.feasible),
               key=lambda r: r.metrics.J)
    auto = plan(problem)
    assert (auto.variant, auto.n) == (best.variant, best.n)
    assert np.array_equal(auto.path, best.path)
