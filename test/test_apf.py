"""Tests of the four APF baselines (mpemda_ros.planners.apf)."""

import time

from mpemda_ros.pipeline import plan
from mpemda_ros.planners import apf
from mpemda_ros.problem import PlanStatus
from mpemda_ros.scene import Cuboid, Pose, Scene, Sphere
import numpy as np
import pytest

APFS = ('APF1', 'APF2', 'APF3', 'APF4')
PLANNERS = {'APF1': apf.plan_apf1, 'APF2': apf.plan_apf2, 'APF3': apf.plan_apf3,
            'APF4': apf.plan_apf4}
STATUSES = {PlanStatus.SUCCEEDED, PlanStatus.LIMIT_VIOLATED, PlanStatus.COLLISION,
            PlanStatus.LOCAL_MINIMUM, PlanStatus.ORBITING, PlanStatus.NO_PATH}
GOAL = np.array([20.0, 0.0, 0.0])
#: Wall-clock bound per raw planner call (they take ~30 ms; the CPU is shared).
TIME_BOUND_S = 2.0


def _free_scene(obstacles=()):
    return Scene(obstacles=tuple(obstacles), walls=(), start=np.zeros(3),
                 straight_length=7.0, goal=GOAL.copy())


def _plate():
    """Return a thin plate across the axis between knee and goal, symmetric about the axis."""
    return Cuboid(size=(0.4, 4.0, 4.0), pose=Pose.from_xyz_rpy([13.0, 0.0, 0.0], [0, 0, 0]))


def _cup():
    """Return a concave cup of spheres on a shell about (14, 0, 0), opening toward the knee."""
    centres = []
    for theta in np.radians(np.arange(0, 76, 15)):
        count = max(1, int(round(2 * np.pi * np.sin(theta) / 0.5)))
        for phi in np.arange(count) * 2 * np.pi / count:
            centres.append([14 + 2.5 * np.cos(theta), 2.5 * np.sin(theta) * np.cos(phi),
                            2.5 * np.sin(theta) * np.sin(phi)])
    return [Sphere(radius=0.45, pose=Pose.from_xyz_rpy(c, [0, 0, 0])) for c in centres]


def _timed(function, *args, **kwargs):
    started = time.perf_counter()
    result = function(*args, **kwargs)
    return result, time.perf_counter() - started


def _planned_min_distance(scene, result):
    """Smallest d_obs along the planned part (from the knee on), on every segment."""
    path = result.path[1:]
    return float(np.min(scene.segment_distance(path[:-1], path[1:], 0.01)))


@pytest.mark.parametrize('variant', APFS)
def test_paper_scene_returns_a_defined_status_in_time(paper_scene, variant, problem_for):
    problem = problem_for(paper_scene, variant=variant, fallback=False)
    raw, elapsed = _timed(PLANNERS[variant], problem, None)
    assert elapsed < TIME_BOUND_S
    assert raw.variant == variant and raw.n is None
    assert raw.status in STATUSES
    # The path is the whole path: start, straight feed to the knee, then the planned part.
    np.testing.assert_allclose(raw.path[0], paper_scene.start)
    np.testing.assert_allclose(raw.path[1], problem.knee)
    result = plan(problem)
    assert result.status in STATUSES
    assert result.metrics is not None and np.isfinite(result.metrics.P_long)
    if result.status is not PlanStatus.SUCCEEDED:
        assert result.reason
    if raw.status is PlanStatus.SUCCEEDED:
        np.testing.assert_allclose(raw.path[-1], paper_scene.goal)


def test_apf1_paper_scene_locks_in_a_local_minimum(paper_scene, problem_for):
    """
    With d0 = 2.5 (Eq. 7's range) the goal, 2.08 from Obs2, is repelled: APF1 locks.

    As the paper's APF1, it does not reach the target; the lock is the classic field's
    minimum beside the goal. APF2's distance correction reaches the goal.
    """
    result = plan(problem_for(paper_scene, variant='APF1', fallback=False))
    assert result.status is PlanStatus.LOCAL_MINIMUM
    lock = np.asarray(result.info['lock_point'])
    assert np.linalg.norm(lock - paper_scene.goal) > apf.DEFAULT_PARAMS.step
    assert 'locked at' in result.reason
    assert plan(problem_for(paper_scene, variant='APF2', fallback=False)).path[-1] == \
        pytest.approx(paper_scene.goal)


def test_apf1_with_a_short_influence_slides_to_the_goal(paper_scene, problem_for):
    """
    With d0 = 2 (below the goal's 2.08 from Obs2) the classic APF reaches the goal.

    The honest evaluation then finds the deflection limit broken (the paper's other finding
    about the APF paths).
    """
    problem = problem_for(paper_scene, variant='APF1')
    raw = apf.plan_apf1(problem, None, apf.ApfParams(influence=2.0))
    np.testing.assert_allclose(raw.path[-1], paper_scene.goal)
    assert raw.status is PlanStatus.SUCCEEDED
    from mpemda_ros.evaluation import evaluate_path
    assert evaluate_path(problem, raw.path).max_psi_deg > 42.5


def test_apf1_locks_when_goal_is_inside_an_obstacle_influence(paper_scene, problem_for):
    """
    d0 = 3 puts the goal (2.08 from Obs2) inside the repulsion: the classic APF locks.

    The distance correction of Fan et al. (APF2) is made for exactly this case and reaches
    the goal with the same gains.
    """
    params = apf.ApfParams(influence=3.0)
    problem = problem_for(paper_scene, variant='APF1')
    locked = apf.plan_apf1(problem, None, params)
    assert locked.status is PlanStatus.LOCAL_MINIMUM
    lock = np.asarray(locked.info['lock_point'])
    assert np.linalg.norm(lock - paper_scene.goal) > params.step
    np.testing.assert_allclose(locked.path[-1], lock)
    assert 'from the goal' in locked.reason
    corrected = apf.plan_apf2(problem, None, params)
    assert corrected.status is PlanStatus.SUCCEEDED
    np.testing.assert_allclose(corrected.path[-1], paper_scene.goal)


@pytest.mark.parametrize('variant', APFS)
def test_obstacle_free_scene_reaches_goal(variant, problem_for):
    scene = _free_scene()
    raw, elapsed = _timed(PLANNERS[variant], problem_for(scene, variant=variant), None)
    assert elapsed < TIME_BOUND_S
    assert raw.status is PlanStatus.SUCCEEDED
    np.testing.assert_allclose(raw.path[-1], GOAL)
    # Nothing repels: every planned point lies on the knee-goal axis.
    np.testing.assert_allclose(raw.path[:, 1:], 0.0, atol=1e-9)
    assert np.all(np.diff(raw.path[:, 0]) > 0.0)


@pytest.mark.parametrize('trap', ['plate', 'cup'])
def test_symmetric_trap_locks_apf1_and_the_others_escape(trap, problem_for):
    obstacles = [_plate()] if trap == 'plate' else _cup()
    scene = _free_scene(obstacles)
    locked = apf.plan_apf1(problem_for(scene, variant='APF1'), None)
    assert locked.status is PlanStatus.LOCAL_MINIMUM
    lock = np.asarray(locked.info['lock_point'])
    assert np.linalg.norm(lock - GOAL) > 4.0
    assert lock[0] < (12.8 if trap == 'plate' else 16.5)     # in front of the trap's back
    np.testing.assert_allclose(lock[1:], 0.0, atol=1e-6)      # symmetric: on the axis
    assert locked.info['lock_obstacle_distance'] > 0.0
    for variant in ('APF2', 'APF3', 'APF4'):
        raw, elapsed = _timed(PLANNERS[variant], problem_for(scene, variant=variant), None)
        assert elapsed < TIME_BOUND_S, variant
        assert raw.status is PlanStatus.SUCCEEDED, (variant, raw.reason)
        np.testing.assert_allclose(raw.path[-1], GOAL)
        assert _planned_min_distance(scene, raw) > 0.0, variant
        if variant != 'APF4':
            assert raw.info['escapes'] >= 1, variant


def test_without_repulsion_the_walk_reports_the_collision(problem_for):
    scene = _free_scene([_plate()])
    raw = apf.plan_apf1(problem_for(scene, variant='APF1'), None, apf.ApfParams(k_rep=0.0))
    assert raw.status is PlanStatus.COLLISION
    assert 'obstacle' in raw.reason
    assert scene.distance(raw.path[-1:])[0] <= 1e-6


@pytest.mark.parametrize('variant', APFS)
def test_cancel_stops_at_once(paper_scene, variant, problem_for):
    calls = []

    def cancel():
        calls.append(1)
        return True

    raw, elapsed = _timed(PLANNERS[variant], problem_for(paper_scene, variant=variant), cancel)
    assert raw.status is PlanStatus.CANCELLED
    assert raw.steps == 0 and len(calls) == 1
    assert elapsed < 0.5
    result = plan(problem_for(paper_scene, variant=variant), cancel)
    assert result.status is PlanStatus.CANCELLED and result.metrics is None


@pytest.mark.parametrize('variant', APFS)
def test_cancel_later_stops_within_one_step(paper_scene, variant, problem_for):
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 10

    raw = PLANNERS[variant](problem_for(paper_scene, variant=variant), cancel)
    assert raw.status is PlanStatus.CANCELLED
    assert raw.steps <= 10


def test_finite_difference_gradient_matches_sphere():
    centre = np.array([1.0, -2.0, 0.5])
    scene = _free_scene([Sphere(radius=1.2, pose=Pose.from_xyz_rpy(centre, [0, 0, 0]))])
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(50, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    points = centre + directions * rng.uniform(1.3, 5.0, size=(50, 1))
    d, grad = apf.distance_gradient(scene, points)
    np.testing.assert_allclose(d, np.linalg.norm(points - centre, axis=1) - 1.2, atol=1e-12)
    np.testing.assert_allclose(grad, directions, atol=1e-7)
    # Inside the obstacle d = 0 and the gradient vanishes.
    d_in, grad_in = apf.distance_gradient(scene, centre[None, :] + 0.1)
    assert d_in[0] == 0.0 and np.all(grad_in == 0.0)


@pytest.mark.parametrize('n_f', [0.0, 2.0])
def test_force_is_minus_gradient_of_potential(paper_scene, n_f):
    """F of ApfField (classic, distance-corrected, with a filling bump) is -grad U."""
    field = apf.ApfField(paper_scene, paper_scene.goal, 1.0, 4.0, 2.0, n_f=n_f, rho0=13.0)
    field.add_bump(np.array([9.0, 0.3, 0.2]), 5.0, 1.0)
    h = 1e-6
    for point in (np.array([9.5, 0.0, 0.0]), np.array([15.0, 0.5, 0.6]),
                  np.array([12.0, -0.3, 1.0])):
        force, d = field.force(point)
        assert 0.0 < d < 2.0
        probes = point + h * np.vstack([np.eye(3), -np.eye(3)])
        u = field.potential(probes)[0]
        numeric = -(u[:3] - u[3:]) / (2 * h)
        np.testing.assert_allclose(force, numeric, rtol=1e-4, atol=1e-4)


def test_apf4_is_deterministic_and_keeps_clearance(paper_scene, problem_for):
    problem = problem_for(paper_scene, variant='APF4')
    first = apf.plan_apf4(problem, None)
    second = apf.plan_apf4(problem, None)
    assert first.status is PlanStatus.SUCCEEDED
    np.testing.assert_array_equal(first.path, second.path)
    assert first.info['iterations'] == second.info['iterations']
    assert first.info['tree_size'] == second.info['tree_size']
    # Every edge is checked with the clearance: the planned part keeps it.
    assert _planned_min_distance(paper_scene, first) > problem.config.robot.clearance
    # The shortcut never lengthens the tree path.
    assert first.info['path_length'] <= first.info['tree_path_length'] + 1e-12
    other = apf.plan_apf4(problem, None, apf.ApfParams(seed=7))
    assert other.status is PlanStatus.SUCCEEDED
    assert other.info['iterations'] != first.info['iterations'] or \
        not np.array_equal(other.path, first.path)


def test_apf4_iteration_bound_gives_no_path(problem_for):
    scene = _free_scene([_plate()])
    raw = apf.plan_apf4(problem_for(scene, variant='APF4'), None,
                        apf.ApfParams(rrt_iterations=5))
    assert raw.status is PlanStatus.NO_PATH
    assert raw.steps <= 5 and 'iterations' in raw.reason


def test_step_cap_bounds_the_walk(problem_for):
    scene = _free_scene()
    raw = apf.plan_apf1(problem_for(scene, variant='APF1'), None,
                        apf.ApfParams(max_steps=20))
    assert raw.status is PlanStatus.LOCAL_MINIMUM
    assert raw.steps == 20 and 'step cap' in raw.reason
