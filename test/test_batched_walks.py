"""The ES and VS walks run in lockstep batches: every batch reproduces the single walks."""

import math
import os

from mpemda_ros import selection
from mpemda_ros.planners.mpemda import plan_mpemda, plan_mpemda_batch, PotentialField
from mpemda_ros.planners.mpemda.search import search_caps_steps, serve, surfaces
from mpemda_ros.problem import PlannerConfig, PlanningProblem, PlanStatus
from mpemda_ros.scene import Cuboid, load_scene, Pose, Scene, Sphere
import numpy as np
import pytest

PAPER = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config',
                     'paper_scene.yaml')

ES = ('ES1', 'ES2', 'ES3')
VS = ('VS1', 'VS2', 'VS3')
VS_N = (1.0, 1.5, 2.0, 3.0)


def paper_problem(**changes):
    scene = load_scene(PAPER)
    return PlanningProblem(scene=scene, start=np.asarray(scene.start, float),
                           goal=np.asarray(scene.goal, float), straight_length=7.0,
                           config=PlannerConfig.from_flat(**changes))


def plain_problem(goal, obstacles=(), **changes):
    scene = Scene(obstacles=tuple(obstacles), walls=(), start=np.zeros(3), straight_length=7.0,
                  goal=np.asarray(goal, float))
    return PlanningProblem(scene=scene, start=np.zeros(3), goal=scene.goal,
                           straight_length=7.0, config=PlannerConfig.from_flat(**changes))


BLOB = Sphere(radius=6.0, pose=Pose.from_xyz_rpy([8.0, 0.0, 0.0], [0, 0, 0]), name='blob')
BALL = Sphere(radius=3.0, pose=Pose.from_xyz_rpy([13.0, 0.0, 0.0], [0, 0, 0]), name='ball')
WALL = Cuboid(size=(1.0, 16.0, 16.0), pose=Pose.from_xyz_rpy([12.0, 0.0, 0.0], [0, 0, 0]),
              name='wall')
SCENES = {
    'paper': lambda: paper_problem(),
    'paper_exact_first': lambda: paper_problem(first_direction_mode='exact'),
    'paper_endgame': lambda: paper_problem(final_connection='endgame'),
    'paper_step_cap': lambda: paper_problem(max_steps=3),
    'empty': lambda: plain_problem((20.0, 0.0, 0.0)),
    'empty_in_range': lambda: plain_problem((8.0, 2.5, 0.0), final_connection='in_range'),
    'blob': lambda: plain_problem((20.0, 0.0, 0.0), (BLOB,)),
    # A wall across the way: a short feed reach ends walks over the length budget, a long
    # one with the weaker euclidean attraction stalls them in front of it; a ball before
    # the goal makes them circle it.
    'wall_budget': lambda: plain_problem((20.0, 0.0, 0.0), (WALL,), num_links=4),
    'wall_stall': lambda: plain_problem((20.0, 0.0, 0.0), (WALL,), aim_distance='euclidean',
                                        num_links=30),
    'ball_stall': lambda: plain_problem((20.0, 0.0, 0.0), (BALL,), aim_distance='euclidean',
                                        num_links=30),
}


def assert_same(single, batched):
    assert batched.status is single.status, (single.variant, single.n)
    assert batched.reason == single.reason
    assert batched.steps == single.steps
    assert batched.path.shape == single.path.shape
    assert np.array_equal(batched.path, single.path)      # to the bit
    for key in ('junction_ok', 'final_ok', 'forward', 'discrete_points', 'chosen_n'):
        assert batched.info[key] == single.info[key], key


@pytest.mark.parametrize('name', sorted(SCENES))
def test_batch_of_all_es_walks_equals_single_walks(name):
    """All three ES variants over the whole n grid in one batch (63 walks)."""
    problem = SCENES[name]()
    specs = [(variant, float(n)) for variant in ES for n in problem.config.search.n_grid()]
    batched = plan_mpemda_batch(problem, specs)
    assert len(batched) == len(specs)
    for (variant, n), result in zip(specs, batched):
        assert (result.variant, result.n) == (variant, n)
        assert_same(plan_mpemda(problem, variant, n), result)


def test_special_scenes_end_as_expected():
    """The constructed cases exercise the termination tests of the batch."""
    expected = {'paper_step_cap': {PlanStatus.NO_PATH}, 'empty': {PlanStatus.SUCCEEDED},
                'empty_in_range': {PlanStatus.ORBITING}}
    for name, statuses in expected.items():
        problem = SCENES[name]()
        specs = [(variant, float(n)) for variant in ES for n in problem.config.search.n_grid()]
        assert {r.status for r in plan_mpemda_batch(problem, specs)} == statuses, name
    problem = SCENES['blob']()
    results = plan_mpemda_batch(problem, [('ES1', 1.0), ('ES3', 1.5)])
    assert results[0].status is PlanStatus.COLLISION


def test_the_scenes_reach_every_end_test():
    """Every end test of the walk ends some walk of the ES scenes (so all are compared)."""
    reasons = set()
    for name in ('paper', 'paper_step_cap', 'empty_in_range', 'wall_budget', 'wall_stall',
                 'ball_stall'):
        problem = SCENES[name]()
        specs = [(variant, float(n)) for variant in ES for n in problem.config.search.n_grid()]
        reasons.update(result.reason.split(' ')[0] + ' ' + result.status.name
                       for result in plan_mpemda_batch(problem, specs))
    assert {'step COLLISION', 'path NO_PATH', 'no LOCAL_MINIMUM', 'circling ORBITING',
            ' SUCCEEDED'} <= reasons
    texts = set()
    for name in ('empty_in_range', 'ball_stall', 'paper_step_cap'):
        problem = SCENES[name]()
        specs = [(variant, float(n)) for variant in ES for n in problem.config.search.n_grid()]
        texts.update(result.reason[:40] for result in plan_mpemda_batch(problem, specs))
    assert any(text.startswith('circling the target: turned') for text in texts)
    assert any(text.startswith('circling the target: no progress') for text in texts)
    assert any(text.startswith('step cap') for text in texts)


def test_mixed_batch_keeps_the_order_and_runs_vs_alone():
    problem = paper_problem()
    specs = [('VS1', 1.0), ('ES3', 1.5), ('ES1', 2.0), ('VS3', None)]
    results = plan_mpemda_batch(problem, specs)
    for (variant, n), result in zip(specs, results):
        alone = plan_mpemda(problem, variant, n)
        assert_same(alone, result)
        # A walk alone reports its own time, as a batch reports each walk's share.
        assert alone.planning_ms > 0.0 and result.planning_ms > 0.0


def test_cancel_stops_every_unfinished_walk_of_a_batch():
    problem = paper_problem()
    specs = [(variant, float(n)) for variant in ES for n in problem.config.search.n_grid()]
    calls = [0]

    def cancel():
        calls[0] += 1
        return calls[0] > 8
    results = plan_mpemda_batch(problem, specs, cancel)
    assert calls[0] == 9                   # once per lockstep step
    cancelled = [r for r in results if r.status is PlanStatus.CANCELLED]
    assert cancelled and all(r.reason == 'cancelled by the caller' for r in cancelled)
    # Walks that ended within 8 lockstep steps keep their result (a closing or a step cap /
    # length budget stop comes at the start of the step after the last one, the other
    # stops right after a step); the others stopped after 8 steps.
    late = (PlanStatus.SUCCEEDED, PlanStatus.NO_PATH)
    for (variant, n), result in zip(specs, results):
        single = plan_mpemda(problem, variant, n)
        if single.steps + (single.status in late) <= 8:
            assert_same(single, result)
        else:
            assert result.status is PlanStatus.CANCELLED and result.steps == 8
            # The planned points so far (backward walks: reversed at the path's end).
            part = len(result.path)
            whole = single.path[:part] if result.info['forward'] else \
                np.vstack([single.path[:2], single.path[len(single.path) - part + 2:]])
            assert np.allclose(result.path, whole, atol=1e-9)


def test_cancel_before_the_first_step():
    problem = paper_problem()
    results = plan_mpemda_batch(problem, [('ES1', 1.0), ('ES3', 2.0)], lambda: True)
    assert [r.status for r in results] == [PlanStatus.CANCELLED] * 2
    assert [r.steps for r in results] == [0, 0]


def test_batched_frames_are_rotations_onto_their_axes():
    # frame_from_axis is frames_from_axes of one axis (one rule): the truth is the property,
    # a proper rotation whose third column is the unit axis.
    rng = np.random.default_rng(3)
    axes = np.vstack([rng.normal(size=(200, 3)), np.eye(3), -np.eye(3), [[0.95, 0.2, 0.0]]])
    frames = selection.frames_from_axes(axes)
    unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    assert np.allclose(frames[:, :, 2], unit, atol=1e-15)
    assert np.allclose(np.einsum('kji,kjl->kil', frames, frames), np.eye(3), atol=1e-14)
    assert np.allclose(np.linalg.det(frames), 1.0, atol=1e-14)
    for axis, frame in zip(axes[::20], frames[::20]):
        assert np.array_equal(frame, selection.frame_from_axis(axis))
    local = np.broadcast_to(selection.cap_local(0.4, 50), (len(axes), 51, 3))
    rotated = selection.rotate_local(local, axes)
    for axis, dirs in zip(axes, rotated):
        assert np.allclose(dirs, selection.cap_directions(axis, 0.4, 50), atol=1e-15)


def single_vs(problem, variant, n):
    """Run the VS walk alone (:mod:`mpemda_ros.planners.mpemda.walk`): a raw PlanResult."""
    return plan_mpemda(problem, variant, n)


VS_SCENES = {
    'paper': lambda rule: paper_problem(vs_rule=rule),
    'paper_endgame': lambda rule: paper_problem(vs_rule=rule, final_connection='endgame'),
    'empty_in_range': lambda rule: plain_problem((8.0, 2.5, 0.0), final_connection='in_range',
                                                 vs_rule=rule),
    'wall_budget': lambda rule: plain_problem((20.0, 0.0, 0.0), (WALL,), num_links=4,
                                              vs_rule=rule),
    'wall_stall': lambda rule: plain_problem((20.0, 0.0, 0.0), (WALL,), aim_distance='euclidean',
                                             num_links=30, vs_rule=rule),
}


@pytest.mark.parametrize('rule', ('greedy', 'rate', 'lookahead'))
@pytest.mark.parametrize('name', sorted(VS_SCENES))
def test_batch_of_vs_walks_equals_single_walks(name, rule):
    """VS1-3 x n_1 in one batch (12 walks), against each walk run alone."""
    problem = VS_SCENES[name](rule)
    specs = [(variant, n) for variant in VS for n in VS_N]
    batched = plan_mpemda_batch(problem, specs)
    for (variant, n), result in zip(specs, batched):
        assert (result.variant, result.n) == (variant, n)
        assert_same(single_vs(problem, variant, n), result)
    if name == 'empty_in_range':
        assert {r.status for r in batched} == {PlanStatus.ORBITING}


def test_vs_batch_shares_its_distance_calls():
    problem = paper_problem()
    specs = [(variant, n) for variant in VS for n in VS_N]
    calls = [0]
    scene = problem.scene
    entries = {name: getattr(scene, name) for name in ('distance', 'field')}

    def counted(entry):
        def call(*args):
            calls[0] += 1
            return entry(*args)
        return call
    # Both entry points of the scene's distance: alone and fused with the field.
    for name, entry in entries.items():
        object.__setattr__(scene, name, counted(entry))
    try:
        plan_mpemda_batch(problem, specs)
        batch = calls[0]
        calls[0] = 0
        for variant, n in specs:
            single_vs(problem, variant, n)
    finally:
        for name in entries:
            object.__delattr__(scene, name)
    assert batch * 4 < calls[0]


def test_cancel_stops_every_unfinished_vs_walk():
    problem = paper_problem()
    specs = [(variant, n) for variant in VS for n in VS_N]
    calls = [0]

    def cancel():
        calls[0] += 1
        return calls[0] > 20
    results = plan_mpemda_batch(problem, specs, cancel)
    cancelled = [r for r in results if r.status is PlanStatus.CANCELLED]
    assert cancelled and all(r.reason == 'cancelled by the caller' for r in cancelled)
    for (variant, n), result in zip(specs, results):
        single = single_vs(problem, variant, n)
        if result.status is not PlanStatus.CANCELLED:
            assert_same(single, result)
            continue
        # Stopped at the start of a step: the planned points so far, the single walk's.
        assert result.steps < single.steps + 1
        assert result.info['chosen_n'] == single.info['chosen_n'][:result.steps]
        part = len(result.path)
        whole = single.path[:part] if result.info['forward'] else \
            np.vstack([single.path[:2], single.path[len(single.path) - part + 2:]])
        assert np.allclose(result.path, whole, atol=1e-9)
    results = plan_mpemda_batch(problem, specs, lambda: True)
    assert {r.status for r in results} == {PlanStatus.CANCELLED}
    assert {r.steps for r in results} == {0}


def test_union_search_is_the_search_of_its_best_cap():
    """A union of one cap searches that cap; a union's choice is its best cap's own."""
    problem = paper_problem()
    rng = np.random.default_rng(5)
    halves = [0.3, 0.6, math.pi, 0.2, 0.45]
    origin = np.tile(problem.knee + [2.0, 0.5, 0.0], (len(halves), 1))
    axis = rng.normal(size=(len(halves), 3))
    length = rng.uniform(0.8, 2.0, len(halves))
    local, patch, cos_limit = surfaces(halves, problem.config.search.candidates)
    field = PotentialField(problem.scene, problem.goal)

    def search(rows, union, speculate=False):
        return serve(search_caps_steps(problem.config.robot.clearance, origin[rows], axis[rows],
                                       length[rows], local[rows], patch[rows],
                                       cos_limit[rows], None, speculate, union),
                     lambda points, rows: field.evaluate(points), problem.scene.distance)
    alone = search(np.arange(len(halves)), False)
    for k in range(len(halves)):
        for speculate in (False, True):
            lone = search(np.array([k]), True, speculate)
            assert lone[5].tolist() == [0]
            for a, b in zip(alone[:5], lone[:5]):
                assert np.array_equal(a[k], b[0])

    def grid_minimum(k):
        dirs = selection.cap_directions(axis[k], halves[k], problem.config.search.candidates)
        energy, d_obs = field.evaluate(origin[k] + length[k] * dirs)
        return np.where(d_obs > problem.config.robot.clearance, energy, np.inf).min()
    # The cap of the union's best grid candidate (no segment fallback in this open space).
    for members in ([0, 1, 2], [3, 4], [4, 2, 0]):
        joint = search(np.array(members), True)
        cap = members[int(joint[5][0])]
        assert cap == min(members, key=grid_minimum) and alone[4][cap]
        for a, b in zip(joint[:5], alone[:5]):
            assert np.array_equal(a[0], b[cap])
