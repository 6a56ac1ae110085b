"""
The COMPLETE planner: feasible paths where the greedy walks fail, honest, bounded, complete.

Constructed scenes where every MPE-MDA walk fails while a path exists (a pocket, a narrow
gap, a goal behind a large obstacle); every path returned passes the publication invariant
and the honest evaluation; the budget and the cancel callback are kept; and the lattice
search finds the one passage of a planar scene that a hand-built lattice path proves.
"""

import dataclasses
import math
import os
import time

from mpemda_ros import evaluation, follow, invariants, selection, sweep
from mpemda_ros.pipeline import plan
from mpemda_ros.planners import complete
from mpemda_ros.planners.complete import (
    build_lattice, CLEARANCE_MARGIN, plan_complete, PSI_MARGIN_DEG, segments_clear,
    turn_limit)
from mpemda_ros.problem import PlanningProblem, PlanStatus
from mpemda_ros.scene import Cuboid, HalfSpace, load_scene, Pose, Scene, scene_from_dict, Sphere
from mpemda_ros.scene_families import constructed
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, 'config', 'paper_scene.yaml')
#: Generous budgets: the first feasible path of these scenes takes 20-700 ms; a loaded
#: machine may take several times that. The tests assert outcomes, never timings.
BUDGET_S = 20.0
FEED_STEP = 0.05
WALKS = ('ES1', 'ES2', 'ES3', 'VS1', 'VS2', 'VS3', 'AUTO')
#: The walks alone: no fallback of a single variant, no COMPLETE stage in AUTO.
WALKS_ONLY = {'fallback': False, 'complete_stage': False}


def box(centre, size):
    """Return an axis-aligned cuboid."""
    return Cuboid(size=tuple(size), pose=Pose.from_xyz_rpy(centre, (0.0, 0.0, 0.0)))


def scene_of(obstacles, goal, walls=()):
    """Return a scene with the paper's start and straight feed (the knee at (7, 0, 0))."""
    return Scene(obstacles=tuple(obstacles), walls=tuple(walls), start=np.zeros(3),
                 straight_length=7.0, goal=np.asarray(goal, float))


def wall(point, normal):
    """Return a half-space wall whose free side is where ``normal`` points."""
    return HalfSpace(point=np.asarray(point, float), normal=np.asarray(normal, float))


PAPER_WALLS = (wall((0, -4, 0), (0, 1, 0)), wall((0, 6, 0), (0, -1, 0)),
               wall((0, 0, -3), (0, 0, 1)), wall((0, 0, 4), (0, 0, -1)))


def pocket_scene():
    """Return the constructed scene ``pocket`` (mpemda_ros.scene_families)."""
    return scene_from_dict(constructed('pocket'))


def gap_scene():
    """Return the constructed scene ``gap``: a plate with one square hole (side 2) at y = 2."""
    return scene_from_dict(constructed('gap'))


def behind_scene():
    """Return the constructed scene ``behind``."""
    return scene_from_dict(constructed('behind'))


def planar_scene():
    """
    Return a 2-D-like scene: walls at z = -+0.8 leave the lattice only its plane z = 0.

    A barrier at x = 13 from the wall y = -4 to the wall y = 6 has one gap, y in [1.5, 3.5].
    """
    walls = (wall((0, 0, -0.8), (0, 0, 1)), wall((0, 0, 0.8), (0, 0, -1)),
             wall((0, -4, 0), (0, 1, 0)), wall((0, 6, 0), (0, -1, 0)))
    return scene_of([box((13.0, -1.75, 0), (0.5, 6.5, 2.0)),
                     box((13.0, 5.25, 0), (0.5, 3.5, 2.0))], (19.0, 0.0, 0.0), walls)


def enclosed_scene():
    """Return the constructed scene ``enclosed``: no path exists."""
    return scene_from_dict(constructed('enclosed'))


def paper_like_scene(seed):
    """
    Return a random scene like the paper's: its walls, a few spheres and cuboids.

    The goal lies in x [16, 23], y [-2.5, 3.5], z [-2, 2.5]; two to five obstacles are
    centred near the line from the knee to the goal; start, knee and goal keep 0.9 from
    them.
    """
    rng = np.random.default_rng(seed)
    knee = np.array([7.0, 0.0, 0.0])
    while True:
        goal = np.array([rng.uniform(16, 23), rng.uniform(-2.5, 3.5), rng.uniform(-2, 2.5)])
        obstacles = []
        for _ in range(rng.integers(2, 6)):
            centre = knee + rng.uniform(0.25, 0.85) * (goal - knee) + rng.normal(0, 1.2, 3)
            pose = Pose.from_xyz_rpy(centre, rng.uniform(-math.pi, math.pi, 3))
            if rng.random() < 0.5:
                obstacles.append(Sphere(radius=rng.uniform(0.7, 1.6), pose=pose))
            else:
                obstacles.append(Cuboid(size=tuple(rng.uniform(0.8, 2.5, 3)), pose=pose))
        scene = scene_of(obstacles, goal, PAPER_WALLS)
        if scene.distance(np.vstack([np.zeros(3), knee, goal])).min() > 0.9:
            return scene


def problem_of(scene, **changes):
    """Return the default problem of a scene."""
    return PlanningProblem.from_scene(scene, **changes)


def assert_honest(problem, result):
    """Assert that the result is feasible under the honest evaluation and passes the invariant."""
    assert result.status is PlanStatus.SUCCEEDED, result.reason
    assert result.variant == 'COMPLETE'
    assert result.info['stage'] == 'complete'
    assert result.info['first_feasible_ms'] is not None
    metrics = evaluation.evaluate_path(problem, result.path)
    assert metrics.feasible
    assert metrics.J == pytest.approx(result.metrics.J, rel=1e-9)
    motion = follow.compute_motion(result.path, follow.ArmModel(), problem.straight_length,
                                   feed_step=FEED_STEP)
    assert invariants.check_plan(problem, result, motion) == []


CONSTRUCTED = {'pocket': pocket_scene, 'gap': gap_scene, 'behind': behind_scene}


@pytest.fixture(scope='module')
def constructed_results():
    """plan_complete's first feasible path on each constructed scene."""
    out = {}
    for name, build in CONSTRUCTED.items():
        problem = problem_of(build())
        out[name] = (problem, plan_complete(problem, deadline=time.perf_counter() + BUDGET_S,
                                            anytime=False))
    return out


@pytest.mark.parametrize('name', sorted(CONSTRUCTED))
def test_the_walks_fail_where_complete_finds_a_path(constructed_results, name):
    problem, result = constructed_results[name]
    for variant in WALKS:
        walk = plan(problem_of(problem.scene, variant=variant, **WALKS_ONLY))
        assert walk.status is not PlanStatus.SUCCEEDED, (variant, walk.reason)
    assert_honest(problem, result)


def test_the_first_feasible_path_does_not_depend_on_time(constructed_results):
    """Without the anytime runs the search is deterministic: the same path at any budget."""
    problem, result = constructed_results['gap']
    again = plan_complete(problem, deadline=time.perf_counter() + 2 * BUDGET_S, anytime=False)
    assert np.array_equal(again.path, result.path)
    assert again.info['expanded'] == result.info['expanded']


def test_an_improve_deadline_now_leaves_only_the_first_path(constructed_results):
    """An improve_deadline already past ends the anytime runs: the first path, as anytime=False."""
    problem, result = constructed_results['gap']
    late = plan_complete(problem, deadline=time.perf_counter() + 2 * BUDGET_S,
                         improve_deadline=time.perf_counter())
    assert np.array_equal(late.path, result.path)
    assert len(late.info['runs']) == len(result.info['runs'])
    assert_honest(problem, late)


def test_the_pocket_path_goes_around_the_tube(constructed_results):
    _, result = constructed_results['pocket']
    middle = result.path[np.argmin(np.abs(result.path[:, 0] - 13.0))]
    assert max(abs(middle[1]), abs(middle[2])) > 2.25 + 0.6


def test_the_gap_path_goes_through_the_hole(constructed_results):
    problem, result = constructed_results['gap']
    cross = _crossing(result.path, 13.0)
    assert abs(cross[1] - 2.0) < 1.0 - 0.6 and abs(cross[2]) < 1.0 - 0.6


def _crossing(path, x):
    """Return the point where a path (increasing in x there) crosses the plane X = x."""
    k = int(np.flatnonzero((path[:-1, 0] <= x) & (path[1:, 0] > x))[0])
    a, b = path[k], path[k + 1]
    return a + (x - a[0]) / (b[0] - a[0]) * (b - a)


def test_anytime_paths_are_honest_on_the_paper_scene():
    problem = problem_of(load_scene(PAPER))
    result = plan_complete(problem, deadline=time.perf_counter() + 1.0)
    assert_honest(problem, result)
    # The anytime runs only replace the best path by one of higher J.
    found = [run['J'] for run in result.info['runs'] if run['status'] == 'found']
    assert found == sorted(found) and result.metrics.J == pytest.approx(found[-1])


def test_every_path_on_random_paper_like_scenes_is_honest():
    succeeded = 0
    for seed in range(10):
        problem = problem_of(paper_like_scene(seed))
        result = plan_complete(problem, deadline=time.perf_counter() + 1.0)
        assert result.status in (PlanStatus.SUCCEEDED, PlanStatus.NO_PATH), result.reason
        if result.succeeded:
            succeeded += 1
            assert_honest(problem, result)
        else:
            assert 'no feasible path' in result.reason
    assert succeeded >= 5


def test_an_enclosed_goal_gives_no_path_within_the_budget():
    problem = problem_of(enclosed_scene())
    budget = 0.2
    started = time.perf_counter()
    result = plan_complete(problem, deadline=started + budget)
    elapsed = time.perf_counter() - started
    assert result.status is PlanStatus.NO_PATH
    assert result.reason.startswith('no feasible path')
    assert str(result.info['expanded']) in result.reason
    assert result.info['expanded'] > 0 and result.variant == 'COMPLETE'
    assert elapsed < 2 * budget + 0.5            # a sanity bound, not a benchmark


def test_a_goal_within_the_clearance_is_no_path_at_once():
    scene = scene_of([Sphere(radius=1.0, pose=Pose.from_xyz_rpy((18.0, 0, 0), (0, 0, 0)))],
                     (18.0, 1.3, 0.0))
    result = plan_complete(problem_of(scene))
    assert result.status is PlanStatus.NO_PATH and 'goal' in result.reason
    assert result.info['expanded'] == 0


def test_an_invalid_problem_is_a_value():
    result = plan_complete(problem_of(behind_scene(), n=0.5))
    assert result.status is PlanStatus.INVALID_INPUT and 'n must be' in result.reason
    no_scene = dataclasses.replace(problem_of(behind_scene()), scene=None)
    result = plan_complete(no_scene)
    assert result.status is PlanStatus.INVALID_INPUT and 'invalid scene' in result.reason
    assert result.variant == 'COMPLETE' and result.info['stage'] == 'complete'


@pytest.mark.parametrize('k', [0, 1, 5])
def test_the_cancel_callback_stops_the_search(k):
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > k

    result = plan_complete(problem_of(behind_scene()), cancel,
                           deadline=time.perf_counter() + BUDGET_S)
    assert result.status is PlanStatus.CANCELLED
    assert len(calls) == k + 1
    assert result.variant == 'COMPLETE' and result.info['stage'] == 'complete'


# ---------------------------------------------------------------- completeness
#: A lattice path (level 0, units of h = L / 4) from the knee through the gap of the
#: planar scene, then straight to the goal: (4, 1), (4, 2), (4, 2), (4, 0), (4, -2).
HAND_STEPS = ((4, 1, 0), (4, 2, 0), (4, 2, 0), (4, 0, 0), (4, -2, 0))


def _hand_path(problem):
    lattice = build_lattice(problem.config.robot.link_length, 1.0, 0)
    points = [problem.knee]
    for step in HAND_STEPS:
        points.append(points[-1] + lattice.spacing * np.array(step, float))
    return np.vstack([problem.start] + points + [problem.goal]), lattice.spacing


def test_the_hand_path_is_a_lattice_path_of_the_planar_scene():
    """Independent truth: the hand path obeys every rule of the lattice's docstring."""
    problem = problem_of(planar_scene())
    path, h = _hand_path(problem)
    L = problem.config.robot.link_length
    theta = turn_limit(problem.config.robot.psi_max_deg, problem.config.robot.psi_limit_deg)
    planned = np.diff(path[1:], axis=0)           # from the knee on
    lengths = np.linalg.norm(planned, axis=1)
    assert np.all(lengths[:-1] >= L) and np.all(lengths[:-1] <= 1.25 * L)
    assert lengths[-1] >= L                       # the connection to the goal
    previous = np.vstack([[1.0, 0, 0], planned[:-1]])
    cosines = np.einsum('ij,ij->i', previous, planned) / (
        np.linalg.norm(previous, axis=1) * lengths)
    assert np.all(cosines >= math.cos(theta))
    # Dense samples every 0.01: the true clearance is within 0.005 of their minimum.
    dense = invariants.dense_min_distance(problem.scene, path, spacing=0.01)
    assert dense - 0.005 > problem.config.robot.clearance + CLEARANCE_MARGIN + 0.001
    assert problem.straight_length + lengths.sum() < problem.length_bounds[1]
    assert _crossing(path, 13.0)[1] == pytest.approx(2.5)
    assert h == L / 4


@pytest.mark.parametrize('weight', [None, 1.0])
def test_the_search_finds_the_one_passage_at_its_resolution(monkeypatch, weight):
    """
    The lattice holds the hand path, so the search must return a path through the gap.

    A* (weight 1) returns one no longer than the hand path; weighted A* one whose planned
    part is at most ``FIRST_WEIGHT`` times as long.
    """
    problem = problem_of(planar_scene())
    hand, _ = _hand_path(problem)
    if weight is None:
        for variant in WALKS:
            assert plan(problem_of(problem.scene, variant=variant, **WALKS_ONLY)).status \
                is not PlanStatus.SUCCEEDED
        weight = complete.FIRST_WEIGHT
    else:
        monkeypatch.setattr(complete, 'FIRST_WEIGHT', weight)
    result = plan_complete(problem, deadline=time.perf_counter() + BUDGET_S, anytime=False)
    assert_honest(problem, result)
    assert result.info['level'] == 0
    feed = problem.straight_length
    assert result.metrics.P_long - feed <= weight * (evaluation.path_length(hand) - feed) + \
        1e-9
    cross = _crossing(result.path, 13.0)
    assert 1.5 + 0.6 < cross[1] < 3.5 - 0.6
    assert np.all(np.abs(result.path[:, 2]) < 1e-12)      # the plane z = 0


def test_a_passage_narrower_than_the_clearance_exhausts_the_lattice():
    """Narrowing the gap to 1.2 (no path keeps 0.6 from both sides): the lattice exhausted."""
    walls = planar_scene().walls
    scene = scene_of([box((13.0, -1.55, 0), (0.5, 6.9, 2.0)),
                      box((13.0, 5.05, 0), (0.5, 3.9, 2.0))], (19.0, 0.0, 0.0), walls)
    result = plan_complete(problem_of(scene), deadline=time.perf_counter() + BUDGET_S)
    assert result.status is PlanStatus.NO_PATH
    assert 'the search exhausted its 2 levels' in result.reason


# ---------------------------------------------------------------- the parts
def test_turn_limit_meets_eq9_with_its_margin():
    theta = turn_limit(40.0, 42.5)
    bound = math.degrees(selection.joint_deflection_bound(theta))
    assert bound == pytest.approx(42.5 - PSI_MARGIN_DEG, abs=1e-9)
    assert math.degrees(theta) < 40.0
    assert turn_limit(30.0, 42.5) == pytest.approx(math.radians(30.0))


def test_the_lattice_steps_and_successors():
    L, theta = 2.0, turn_limit(40.0, 42.5)
    lattice = build_lattice(L, theta, 0)
    norms = np.linalg.norm(lattice.steps, axis=1)
    assert len(lattice.steps) == 264 and np.all((norms >= 4) & (norms <= 5))
    # Brute force over all integer vectors of the box.
    count = sum(1 for i in range(-5, 6) for j in range(-5, 6) for k in range(-5, 6)
                if 16 <= i * i + j * j + k * k <= 25)
    assert count == len(lattice.steps)
    assert np.allclose(lattice.lengths, norms * L / 4)
    assert tuple(lattice.steps[lattice.feed]) == (4, 0, 0)
    for v in (0, lattice.feed, 100):
        steps = lattice.steps.astype(float)
        cosines = steps @ steps[v] / (np.linalg.norm(steps, axis=1) * norms[v])
        angles = np.degrees(np.arccos(np.clip(cosines, -1, 1)))
        inside = np.zeros(len(steps), bool)
        inside[lattice.successors[v]] = True
        assert np.all(angles[inside] <= math.degrees(theta) + 1e-9)
        assert np.all(angles[~inside] > math.degrees(theta) - 1e-9)
        assert 26 <= inside.sum() <= 32


def test_segments_clear_agrees_with_dense_sampling():
    scene = load_scene(PAPER)
    rng = np.random.default_rng(3)
    a = rng.uniform([7, -4, -3], [20, 6, 4], (400, 3))
    b = a + rng.normal(0, 1.5, (400, 3))
    c = 0.6
    clear = segments_clear(scene, a, b, scene.distance(a), scene.distance(b), c)
    dense = np.array([invariants.dense_min_distance(scene, np.vstack([p, q]), 0.002)
                      for p, q in zip(a, b)])
    # A clear segment has no sample within c; a segment whose samples keep c + 0.002
    # (its true clearance is then above c + 0.001) is clear.
    assert np.all(dense[clear] > c)
    assert np.all(clear[dense > c + 0.002])
    assert 50 < clear.sum() < 350


def test_eq9_bounds_paths_of_long_steps():
    """Segments >= L turning <= theta: the evaluated motion keeps Eq. 9's bound of theta."""
    rng = np.random.default_rng(7)
    arm = follow.ArmModel()
    theta = turn_limit(40.0, 42.5)
    bound = math.degrees(selection.joint_deflection_bound(theta))
    worst = 0.0
    for trial in range(150):
        points, u, total = [np.zeros(3), np.array([7.0, 0, 0])], np.array([1.0, 0, 0]), 0.0
        while True:
            length = 2.0 * (1.0 + (0.0 if trial % 2 else rng.uniform(0, 0.5)))
            if total + length > 15.9:
                break
            turn = theta * (1.0 if trial % 3 else rng.uniform(0, 1))
            azimuth = rng.uniform(0, 2 * math.pi)
            u = selection.frame_from_axis(u) @ np.array([
                math.sin(turn) * math.cos(azimuth), math.sin(turn) * math.sin(azimuth),
                math.cos(turn)])
            points.append(points[-1] + length * u)
            total += length
        worst = max(worst, sweep.sweep_limits(np.vstack(points), arm, 7.0).max_psi_deg)
    assert worst <= bound + 1e-6
    assert worst > bound - 1.0                # the bound is nearly reached: it is tight
