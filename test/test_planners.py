"""MPE-MDA planners and their honest evaluation on the paper's scene and constructed cases."""

import json
import math

from mpemda_ros import cli, follow
from mpemda_ros.evaluation import objective_J, path_length
from mpemda_ros.pipeline import (
    MPE_MDA, plan, register, registry, sweep, unknown_variant, unregister, variants)
from mpemda_ros.planners.mpemda import plan_mpemda
from mpemda_ros.problem import PlannerConfig, PlanningProblem, PlanResult, PlanStatus
from mpemda_ros.scene import Pose, Scene, Sphere
import numpy as np
import pytest


def empty_scene(goal=(20.0, 0.0, 0.0)):
    return Scene(obstacles=(), walls=(), start=np.zeros(3), straight_length=7.0,
                 goal=np.asarray(goal, float))


# The tests that use it are marked slow: the sweeps take about 3 s.
@pytest.fixture(scope='module')
def sweeps(paper_scene, problem_for):
    """Each MPE-MDA variant over the default n grid (computed once for the module)."""
    return {variant: sweep(problem_for(paper_scene, variant=variant), variant)
            for variant in variants(MPE_MDA)}


def test_the_registry_lists_the_papers_planners_and_auto():
    """Independent truth: the ten algorithms of Table 4, COMPLETE and AUTO, in order."""
    assert variants() == ('ES1', 'ES2', 'ES3', 'VS1', 'VS2', 'VS3', 'APF1', 'APF2', 'APF3',
                          'APF4', 'COMPLETE', 'AUTO')
    assert variants(MPE_MDA) == ('ES1', 'ES2', 'ES3', 'VS1', 'VS2', 'VS3')
    assert variants('APF') == ('APF1', 'APF2', 'APF3', 'APF4')
    assert tuple(registry()) == variants()
    assert unknown_variant('ES1') is None and unknown_variant('APF1', MPE_MDA)
    with pytest.raises(ValueError):
        register('ES1', family=MPE_MDA)(lambda problem, cancel=None: None)


def test_a_new_planner_is_one_registration(paper_scene, problem_for, capsys):
    """A toy planner registered once: plan() runs and evaluates it, the CLI offers it."""
    calls = []

    def toy(problem, cancel=None):
        calls.append(problem.config.variant)
        path = np.vstack([problem.start, problem.knee, problem.goal])
        return PlanResult(status=PlanStatus.SUCCEEDED, variant='TOY', path=path, steps=1)

    register('TOY', family='toy')(toy)
    try:
        assert variants()[-1] == 'TOY' and variants('toy') == ('TOY',)
        result = plan(problem_for(paper_scene, variant='TOY', fallback=False))
        assert calls == ['TOY'] and result.variant == 'TOY' and result.steps == 1
        # The pipeline evaluated the toy's path: P_long of start -> knee -> goal.
        knee = paper_scene.start + np.array([paper_scene.straight_length, 0.0, 0.0])
        length = np.linalg.norm(knee - paper_scene.start) + np.linalg.norm(paper_scene.goal - knee)
        assert result.metrics.P_long == pytest.approx(length, abs=1e-12)
        assert cli.build_parser().parse_args(['--variant', 'TOY']).variant == 'TOY'
        code = cli.main(['--variant', 'TOY', '--json'])
        printed = json.loads(capsys.readouterr().out)
        assert printed['variant'] == 'TOY' and printed['status'] == result.status.value
        assert code == (0 if result.succeeded else 1) and len(calls) == 2
    finally:
        unregister('TOY')
    assert 'TOY' not in variants()
    gone = plan(problem_for(paper_scene, variant='TOY'))
    assert gone.status is PlanStatus.INVALID_INPUT and 'no planner registered as' in gone.reason
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(['--variant', 'TOY'])
    capsys.readouterr()


def test_table4_J_column_is_eq8_of_its_other_columns():
    """Independent truth: the paper's own rows (Table 4) through Eq. 8."""
    rows = [(22.5, 35.21, 1.03, 3.71), (22.17, 38.78, 0.9, 0.98), (22.88, 37.88, 0.78, 0.11),
            (20.73, 35.71, 0.95, 74.84), (20.74, 30.1, 0.84, 42.30)]
    for P, psi, d, J100 in rows:
        J, psi_ok, clear_ok, len_ok = objective_J(P, psi, d, (20.0, 23.0))
        assert psi_ok and clear_ok and len_ok
        # The table rounds its inputs to 2 decimals: compare to that precision.
        assert 100 * J == pytest.approx(J100, rel=0.06, abs=0.01)
    assert objective_J(16.71, 57.35, 0.17, (20.0, 23.0))[0] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize('variant', variants(MPE_MDA))
def test_every_variant_finds_a_feasible_path_in_its_sweep(sweeps, variant):
    best = sweeps[variant]
    assert best.status is PlanStatus.SUCCEEDED, best.reason
    m = best.metrics
    assert m.feasible and m.max_psi_deg < 42.5 and m.min_d_obs > 0.6 and 20 < m.P_long < 23
    assert best.metrics.J == max(r.metrics.J for r in best.sweep
                                 if r.status is PlanStatus.SUCCEEDED)


@pytest.mark.slow
@pytest.mark.parametrize('variant', variants(MPE_MDA))
def test_metrics_are_recomputed_independently(paper_scene, problem_for, sweeps, variant):
    """P_long, min d_obs (dense sampling) and max psi (brute-force chain) agree."""
    best = sweeps[variant]
    path = best.path
    assert np.allclose(path[0], paper_scene.start) and np.allclose(path[-1], paper_scene.goal)
    assert best.metrics.P_long == pytest.approx(path_length(path), abs=1e-12)
    t = np.linspace(0.0, 1.0, 401)[None, :, None]
    dense = (path[:-1, None, :] + t * (path[1:] - path[:-1])[:, None, :]).reshape(-1, 3)
    sampled_min = float(np.min(paper_scene.distance(dense)))
    assert best.metrics.min_d_obs <= sampled_min + 1e-12
    assert best.metrics.min_d_obs >= sampled_min - 0.01
    # max psi from a uniform fine feed grid: never above the reported value, and close.
    arm = follow.ArmModel()
    feed_end = follow.compute_motion(path, arm, 7.0).feed_end
    joints = follow.joint_positions(path, np.linspace(0.0, feed_end, 4000), arm)
    assert np.linalg.norm(joints[-1, -1] - path[-1]) < 1e-9
    grid_max = float(np.degrees(follow.deflection_angles(joints)).max())
    # The motion is sampled (max psi stable to 0.05 deg under step halving).
    assert grid_max <= best.metrics.max_psi_deg + 0.05
    assert grid_max >= best.metrics.max_psi_deg - 0.3
    J, *_ = objective_J(best.metrics.P_long, best.metrics.max_psi_deg, best.metrics.min_d_obs,
                        (20.0, 23.0))
    assert best.metrics.J == pytest.approx(J)


@pytest.mark.slow
def test_es3_at_the_papers_n_is_near_its_row(sweeps):
    """
    ES3 at the paper's n = 1.5 is near its row of Table 4.

    The row: 20.73 / 35.71 deg / 0.95 (an independent reading: 20.98 / 36.6 / 0.95 with the
    squared d_aim).
    """
    row = [r for r in sweeps['ES3'].sweep if abs(r.n - 1.5) < 1e-9][0]
    m = row.metrics
    assert row.status is PlanStatus.SUCCEEDED
    assert abs(m.P_long - 20.73) < 0.4 and abs(m.max_psi_deg - 35.71) < 2.0
    assert abs(m.min_d_obs - 0.95) < 0.05


@pytest.mark.slow
def test_discrete_points_keep_the_clearance(paper_scene, sweeps):
    """Candidates inside the clearance are never chosen while free ones exist."""
    for best in sweeps.values():
        inner = best.path[2:-1]   # after start and knee, before the goal
        assert np.all(paper_scene.distance(inner) > 0.6)


@pytest.mark.slow
def test_backward_paths_are_reversed_and_join_the_straight_feed(paper_scene, sweeps):
    for variant in ('ES2', 'ES3', 'VS2', 'VS3'):
        best = sweeps[variant]
        path = best.path
        assert np.allclose(path[0], [0, 0, 0]) and np.allclose(path[1], [7, 0, 0])
        assert np.allclose(path[-1], [20, 0, 0])
        first = path[2] - path[1]
        n = best.n
        limit = 2 * math.radians(40.0) / (n + 1)
        inside = first[0] / np.linalg.norm(first) >= math.cos(limit) - 1e-9
        assert best.info['junction_ok'] == bool(inside)


def test_es2_takes_the_fixed_first_direction_exactly(paper_scene, problem_for):
    problem = problem_for(paper_scene, variant='ES2', n=1.5, first_direction_mode='exact')
    result = plan_mpemda(problem, 'ES2', 1.5)
    step = result.path[-2] - result.path[-1]       # first planned step, seen backward
    assert step / np.linalg.norm(step) == pytest.approx([0.0, 0.0, 1.0], abs=1e-12)
    goal_pose = problem_for(paper_scene, variant='ES2', n=1.5, first_direction_mode='exact')
    goal_pose = PlanningProblem(scene=paper_scene, start=goal_pose.start, goal=goal_pose.goal,
                                straight_length=7.0, config=goal_pose.config,
                                goal_direction=np.array([0.0, 1.0, 0.0]))
    result = plan_mpemda(goal_pose, 'ES2', 1.5)
    step = result.path[-2] - result.path[-1]
    assert step / np.linalg.norm(step) == pytest.approx([0.0, -1.0, 0.0], abs=1e-12)


def test_es_steps_have_length_l_n_and_turn_at_most_gamma_n(paper_scene, problem_for):
    n = 1.5
    result = plan_mpemda(problem_for(paper_scene, variant='ES1', n=n), 'ES1', n)
    psi = math.radians(40.0)
    ln = 2.0 * math.sin(psi / (2 * n)) / math.sin(psi / 2)
    planned = result.path[1:-1]        # knee .. last discrete point
    steps = np.diff(planned, axis=0)
    assert np.allclose(np.linalg.norm(steps, axis=1), ln, atol=1e-9)
    unit = steps / np.linalg.norm(steps, axis=1)[:, None]
    assert math.degrees(math.acos(unit[0, 0])) <= math.degrees(2 * psi / (n + 1)) + 1e-6
    turns = np.degrees(np.arccos(np.clip(np.sum(unit[1:] * unit[:-1], axis=1), -1, 1)))
    assert np.all(turns <= math.degrees(psi / n) + 1e-6)


@pytest.mark.slow
def test_vs_differs_from_es_with_n_1(paper_scene, sweeps, problem_for):
    vs = plan_mpemda(problem_for(paper_scene, variant='VS3', n=1.0), 'VS3', 1.0)
    es = plan_mpemda(problem_for(paper_scene, variant='ES3', n=1.0), 'ES3', 1.0)
    assert set(vs.info['chosen_n']) - {1.0}
    assert len(vs.path) != len(es.path) or not np.allclose(vs.path, es.path)


def test_greedy_vs_collapses_to_n_1(paper_scene, problem_for):
    """docs/paper_notes.md point 6: the literal rule picks n = 1 after the first step."""
    greedy = plan_mpemda(problem_for(paper_scene, variant='VS3', n=1.0, vs_rule='greedy'),
                         'VS3', 1.0)
    es = plan_mpemda(problem_for(paper_scene, variant='ES3', n=1.0), 'ES3', 1.0)
    assert set(greedy.info['chosen_n']) == {1.0}
    # Same discrete points as ES with n = 1 (VS only closes later: its reach is its
    # shortest admissible step).
    common = len(es.path) - 1
    assert np.allclose(greedy.path[:common], es.path[:common])


@pytest.mark.slow
def test_auto_returns_the_best_feasible_J(paper_scene, sweeps, problem_for):
    result = plan(problem_for(paper_scene, variant='AUTO'))
    assert result.status is PlanStatus.SUCCEEDED
    config = PlannerConfig()
    assert len(result.sweep) == 3 * len(config.search.n_grid()) + 3 * len(config.search.vs_n_set)
    # AUTO's best is the best of the ES sweeps and of VS at each n_1 of the VS set.
    candidates = [sweeps[v].metrics.J for v in ('ES1', 'ES2', 'ES3')]
    candidates += [r.metrics.J for v in ('VS1', 'VS2', 'VS3') for r in sweeps[v].sweep
                   if r.n in config.search.vs_n_set and r.status is PlanStatus.SUCCEEDED]
    assert result.metrics.J == pytest.approx(max(candidates))
    assert result.metrics.min_body_clearance > 0.0


def test_cancel_stops_at_once(paper_scene, problem_for):
    calls = []

    def cancel():
        calls.append(1)
        return True
    for variant in ('ES3', 'VS1', 'AUTO'):
        calls.clear()
        result = plan(problem_for(paper_scene, variant=variant), cancel)
        assert result.status is PlanStatus.CANCELLED
        assert len(calls) <= 2


def test_cancel_midway(paper_scene, problem_for):
    count = [0]

    def cancel():
        count[0] += 1
        return count[0] > 3
    result = plan(problem_for(paper_scene, variant='ES3', n=1.5), cancel)
    assert result.status is PlanStatus.CANCELLED
    assert result.steps == 3


@pytest.mark.parametrize('changes, words', [
    ({'variant': 'XYZ'}, 'unknown variant'),
    ({'n': 0.5}, 'n must be >= 1'),
    ({'psi_max_deg': 45.0}, 'below psi_limit_deg'),
    ({'link_length': -1.0}, 'link_length'),
    ({'n': float('nan')}, 'finite'),
    ({'aim_distance': 'manhattan'}, 'aim_distance'),
])
def test_invalid_configuration_is_a_status(paper_scene, changes, words, problem_for):
    result = plan(problem_for(paper_scene, **changes))
    assert result.status is PlanStatus.INVALID_INPUT
    assert words in result.reason


def test_invalid_problem_is_a_status(paper_scene):
    bad = PlanningProblem(scene=paper_scene, start=np.zeros(3), goal=np.array([np.nan, 0, 0]),
                          straight_length=7.0)
    result = plan(bad)
    assert result.status is PlanStatus.INVALID_INPUT and 'goal' in result.reason


def test_step_cap_is_no_path(paper_scene, problem_for):
    result = plan(problem_for(paper_scene, variant='ES3', n=1.5, max_steps=3,
                              fallback=False))
    assert result.status is PlanStatus.NO_PATH and 'step cap' in result.reason


def test_orbiting_is_detected():
    """
    A walk that circles its goal is detected within one turn.

    The goal is inside the smallest turning circle (radius 2.92) of a forward plan that may
    only close in range: the walk circles it.
    """
    scene = empty_scene((8.0, 2.5, 0.0))
    for variant in ('ES1', 'VS1'):
        config = PlannerConfig.from_flat(variant=variant, n=1.0, final_connection='in_range')
        problem = PlanningProblem(scene=scene, start=np.zeros(3), goal=scene.goal,
                                  straight_length=7.0, config=config)
        result = plan(problem)
        assert result.status is PlanStatus.ORBITING
        assert 'circling' in result.reason
        # One turn of the circle of radius 2.92 is about 18.3 long: a few steps more at most.
        assert path_length(result.path) - 7.0 < 2 * 2 * math.pi * 2.92


def test_collision_when_every_candidate_is_inside():
    """The knee inside a large sphere: no free candidate exists, the plan stops."""
    blob = Sphere(radius=6.0, pose=Pose.from_xyz_rpy([8.0, 0.0, 0.0], [0, 0, 0]), name='blob')
    scene = Scene(obstacles=(blob,), walls=(), start=np.zeros(3), straight_length=7.0,
                  goal=np.array([20.0, 0.0, 0.0]))
    problem = PlanningProblem(scene=scene, start=np.zeros(3), goal=scene.goal,
                              straight_length=7.0, config=PlannerConfig(variant='ES1', n=1.0))
    result = plan(problem)
    assert result.status is PlanStatus.COLLISION


def test_unreachable_limit_is_reported(paper_scene, problem_for):
    """A tiny clearance-free detour is impossible: a clearance of 3 fails honestly."""
    result = plan(problem_for(paper_scene, variant='ES3', n=1.5, clearance=3.0))
    assert result.status in (PlanStatus.LIMIT_VIOLATED, PlanStatus.COLLISION,
                             PlanStatus.NO_PATH, PlanStatus.ORBITING)
    assert result.reason


def test_empty_scene_goes_straight():
    scene = empty_scene()
    problem = PlanningProblem(scene=scene, start=np.zeros(3), goal=scene.goal,
                              straight_length=7.0,
                              config=PlannerConfig.from_flat(variant='ES1', n=1.0,
                                                             fallback=False))
    result = plan(problem)
    assert result.status is PlanStatus.LIMIT_VIOLATED    # straight: J's (P_long - 20) is 0
    assert result.metrics.max_psi_deg < 1e-6
    assert result.metrics.P_long == pytest.approx(20.0)
    assert not result.metrics.length_ok


def test_planning_is_deterministic(paper_scene, problem_for):
    a = plan(problem_for(paper_scene, variant='VS3', n=1.0))
    b = plan(problem_for(paper_scene, variant='VS3', n=1.0))
    assert np.array_equal(a.path, b.path)
