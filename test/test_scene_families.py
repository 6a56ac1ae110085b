"""Scene families: determinism, every family's constraints on 50 seeds, round trip, CLI."""

import math
import os
import warnings

from mpemda_ros import cli, scene_families
from mpemda_ros.problem import PlannerConfig
from mpemda_ros.scene import (
    Cuboid, load_scene, PointCloud, scene_from_dict, scene_to_dict)
import numpy as np
import pytest
import yaml

SEEDS = range(50)
KNEE = np.array([7.0, 0.0, 0.0])
PRIMITIVES = ('sphere', 'cuboid', 'cylinder', 'cone', 'incomplete_cylinder')
#: Spacing of the samples of the straight run (the sampled minimum is >= the true one).
RUN_SAMPLES = np.linspace([0.0, 0.0, 0.0], KNEE, 3501)


def _load(data):
    with warnings.catch_warnings():
        warnings.simplefilter('error')          # a start or goal in an obstacle would warn
        return scene_from_dict(data)


def _body_centre(obstacle):
    kind = obstacle['type']
    return np.zeros(3) if kind in ('sphere', 'cuboid') else \
        np.array([0.0, 0.0, 0.5 * obstacle['height']])


def _scale(obstacle, paper_sizes):
    """Return the size factors of a primitive relative to the paper's of its type."""
    base = paper_sizes[obstacle['type']]
    factors = []
    for key, value in base.items():
        mine = obstacle[key]
        factors += [m / b for m, b in zip(mine, value)] if isinstance(value, list) else \
            [mine / value]
    return np.array(factors)


def _cuboid_surface(cuboid, n=80):
    """Grid points on the six faces of a cuboid, in the world frame."""
    half = np.array(cuboid.size) / 2.0
    faces = []
    for axis in range(3):
        o1, o2 = [k for k in range(3) if k != axis]
        u, v = np.meshgrid(np.linspace(-half[o1], half[o1], n),
                           np.linspace(-half[o2], half[o2], n), indexing='ij')
        for sign in (-1.0, 1.0):
            p = np.zeros((u.size, 3))
            p[:, axis] = sign * half[axis]
            p[:, o1] = u.ravel()
            p[:, o2] = v.ravel()
            faces.append(p)
    return cuboid.pose.to_world(np.concatenate(faces))


@pytest.fixture(scope='module')
def generated():
    return {family: [scene_families.generate(family, seed) for seed in SEEDS]
            for family in scene_families.FAMILIES}


def test_families_are_the_four_of_the_docs():
    assert scene_families.FAMILIES == ('paper', 'clutter', 'sensor', 'narrow')


def test_the_copied_constants_are_the_paper_scenes(paper_scene):
    paper = scene_to_dict(paper_scene)
    assert [dict(w) for w in scene_families.PAPER_WALLS] == paper['walls']
    sizes = {}
    for o in paper['obstacles']:
        sizes[o['type']] = {k: v for k, v in o.items() if k not in ('name', 'type', 'pose')}
    assert sizes == scene_families.PAPER_SIZES
    assert scene_families.NARROW_CLEARANCE == PlannerConfig().robot.clearance


@pytest.mark.slow
@pytest.mark.parametrize('family', scene_families.FAMILIES)
def test_same_seed_same_scene_different_seeds_differ(family, generated):
    for seed in (0, 7, 49):
        assert scene_families.generate(family, seed) == generated[family][seed]
    goals = {tuple(d['goal']) for d in generated[family]}
    assert len(goals) == len(SEEDS)
    assert generated[family][0]['obstacles'] != generated[family][1]['obstacles']


@pytest.mark.slow
@pytest.mark.parametrize('family', scene_families.FAMILIES)
def test_common_constraints(family, generated, paper_scene):
    """Start, feed, walls, goal box and the exclusions around the straight run and goal."""
    walls = scene_to_dict(paper_scene)['walls']
    for data in generated[family]:
        scene = _load(data)
        assert data['start'] == [0.0, 0.0, 0.0] and data['straight_length'] == 7.0
        assert data['walls'] == walls
        for value, (low, high) in zip(data['goal'], scene_families.GOAL_BOX):
            assert low <= value <= high
        assert scene_families.GOAL_BOX == ((16.0, 23.0), (-2.5, 3.5), (-2.0, 2.5))
        count = len(scene.obstacles)
        run = scene.distances_by_obstacle(RUN_SAMPLES)[:, :count].min(axis=0)
        goal = scene.distances_by_obstacle(scene.goal[None, :])[0, :count]
        assert np.all(run >= 1.2) and np.all(goal >= 1.2), (run, goal)
        names = [o['name'] for o in data['obstacles']]
        assert len(set(names)) == len(names)


def _primitive_checks(data, paper_sizes):
    """Sizes, placement along the line K -> goal and inside the walls of each primitive."""
    goal = np.array(data['goal'])
    line = goal - KNEE
    primitives = [o for o in data['obstacles'] if o['type'] != 'cloud']
    for o in primitives:
        assert o['type'] in PRIMITIVES
        factors = _scale(o, paper_sizes)
        assert np.allclose(factors, factors[0], rtol=0, atol=1e-12)
        assert 0.5 <= factors[0] <= 1.5
        pose = o['pose']
        rpy = pose['rpy']
        assert -math.pi <= rpy[0] <= math.pi and -math.pi / 2 <= rpy[1] <= math.pi / 2
        obstacle = _load(dict(data, obstacles=[o])).obstacles[0]
        centre = obstacle.pose.to_world(_body_centre(o)[None, :])[0]
        along = np.dot(centre - KNEE, line) / np.dot(line, line)
        assert 0.05 - 1e-9 <= along <= 1.0 + 1e-9
        assert -4.0 < centre[1] < 6.0 and -3.0 < centre[2] < 4.0
    return primitives


@pytest.mark.slow
@pytest.mark.parametrize('family, low, high', [('paper', 3, 8), ('clutter', 10, 20)])
def test_primitive_families(family, low, high, generated):
    kinds = set()
    axes = []
    for data in generated[family]:
        primitives = _primitive_checks(data, scene_families.PAPER_SIZES)
        assert len(primitives) == len(data['obstacles'])
        assert low <= len(primitives) <= high
        kinds |= {o['type'] for o in primitives}
        for o in primitives:
            obstacle = _load(dict(data, obstacles=[o])).obstacles[0]
            axes.append(obstacle.pose.rotation[:, 2])
    assert kinds == set(PRIMITIVES)
    # Uniformly random rotations: the body z axes are spread evenly over the sphere (mean
    # about 0, each squared component about 1/3; ~1/sqrt(count) off by chance).
    axes = np.array(axes)
    assert np.linalg.norm(axes.mean(axis=0)) < 0.2
    assert np.allclose((axes ** 2).mean(axis=0), 1.0 / 3.0, atol=0.1)


@pytest.mark.slow
def test_sensor_family(generated):
    for data in generated['sensor']:
        primitives = _primitive_checks(data, scene_families.PAPER_SIZES)
        assert 3 <= len(primitives) <= 8
        clouds = [o for o in data['obstacles'] if o['type'] == 'cloud']
        assert 1 <= len(clouds) <= 3
        assert len(primitives) + len(clouds) == len(data['obstacles'])
        scene = _load(data)
        goal = np.array(data['goal'])
        for o, obstacle in zip(data['obstacles'], scene.obstacles):
            if o['type'] != 'cloud':
                continue
            assert isinstance(obstacle, PointCloud) and 'file' not in o
            assert 100 <= len(o['points']) <= 2000
            # Near the corridor: the blob's mean lies close to the segment K -> goal.
            mean = obstacle.world_points.mean(axis=0)
            t = np.clip(np.dot(mean - KNEE, goal - KNEE) / np.dot(goal - KNEE, goal - KNEE),
                        0.0, 1.0)
            assert np.linalg.norm(mean - (KNEE + t * (goal - KNEE))) < 5.0


#: The paper's walls alone: the free space the narrow family's plates must close.
WALLS = scene_from_dict({'start': [0.0, 0.0, 0.0], 'straight_length': 7.0,
                         'goal': list(KNEE), 'walls': list(scene_families.PAPER_WALLS)})


@pytest.mark.slow
def test_narrow_family(generated):
    """Two plates the gap apart (2 clearance + 0.4..1.5): the only way through, off the line."""
    clearance = PlannerConfig().robot.clearance
    gaps, depths = [], []
    for data in generated['narrow']:
        scene = _load(data)
        assert len(scene.obstacles) == 2
        assert all(isinstance(o, Cuboid) for o in scene.obstacles)
        first, second = scene.obstacles
        # Sampled on the surface: an upper bound of the distance, exact at parallel faces.
        gap = min(second.distance(_cuboid_surface(first)).min(),
                  first.distance(_cuboid_surface(second)).min())
        assert 2 * clearance + 0.4 - 1e-9 <= gap <= 2 * clearance + 1.5 + 1e-9
        # The plates' common frame: centres, the thin axis d and the gap's axes u, w.
        centres = [o.pose.to_world(np.zeros((1, 3)))[0] for o in scene.obstacles]
        axes = first.pose.to_world(np.eye(3)) - centres[0]
        middle = 0.5 * (centres[0] + centres[1])
        d, w = axes[0], axes[2]
        u = (centres[1] - centres[0]) / np.linalg.norm(centres[1] - centres[0])
        assert abs(np.dot(u, axes[1])) == pytest.approx(1.0, abs=1e-12)
        # The mid-plane inside the walls is closed but for the gap: every sample there is in
        # a plate or within gap / 2 of the gap's middle across it.
        a, b = np.meshgrid(np.arange(-15.0, 15.0, 0.1), np.arange(-15.0, 15.0, 0.1))
        plane = middle + a.reshape(-1, 1) * u + b.reshape(-1, 1) * w
        plane = plane[WALLS.distance(plane) > 0.0]
        blocked = np.minimum(first.distance(plane), second.distance(plane)) <= 0.0
        open_ = np.abs((plane - middle) @ u) < gap / 2
        assert plane.shape[0] > 5000 and np.all(blocked | open_)
        assert np.any(open_ & ~blocked)
        # The line K -> goal runs 0.5-1.5 inside a plate where it crosses the mid-plane.
        t = np.dot(middle - KNEE, d) / np.dot(scene.goal - KNEE, d)
        assert 0.0 < t < 1.0
        cross = KNEE + t * (scene.goal - KNEE)
        depth = abs(np.dot(cross - middle, u)) - gap / 2
        assert 0.5 - 1e-9 <= depth <= 1.5 + 1e-9
        assert min(first.distance(cross[None])[0], second.distance(cross[None])[0]) <= 0.0
        gaps.append(gap)
        depths.append(depth)
    assert max(gaps) - min(gaps) > 0.5 and max(depths) - min(depths) > 0.5


def _assert_same_scene(data, again):
    """Assert that the structure and values come back; poses to rounding, distances too."""
    assert again.keys() == data.keys()
    for key in data:
        if key != 'obstacles':
            assert again[key] == data[key]
    assert len(again['obstacles']) == len(data['obstacles'])
    for a, b in zip(data['obstacles'], again['obstacles']):
        assert {k: v for k, v in a.items() if k != 'pose'} == \
            {k: v for k, v in b.items() if k != 'pose'}
        for part in ('xyz', 'rpy'):
            assert np.allclose(a['pose'][part], b['pose'][part], rtol=0, atol=1e-12)
    points = np.random.default_rng(5).uniform([-1, -5, -4], [25, 7, 5], size=(2000, 3))
    assert np.allclose(_load(data).distance(points), _load(again).distance(points),
                       rtol=0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize('family', scene_families.FAMILIES)
def test_round_trip(family, generated, tmp_path):
    for data in generated[family][:3]:
        _assert_same_scene(data, scene_to_dict(_load(data)))
        text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
        assert yaml.safe_load(text) == data
        path = tmp_path / 'scene.yaml'
        path.write_text(text)
        _assert_same_scene(data, scene_to_dict(load_scene(str(path))))


@pytest.mark.parametrize('family, seed, message', [
    ('torus', 1, 'unknown scene family'), ('paper', -1, 'non-negative integer'),
    ('paper', 1.5, 'non-negative integer'), ('paper', True, 'non-negative integer'),
    ('paper', '3', 'non-negative integer')])
def test_bad_family_or_seed(family, seed, message):
    with pytest.raises(ValueError, match=message):
        scene_families.generate(family, seed)


def test_cli_writes_the_scene(tmp_path, capsys):
    out = tmp_path / 'sensor.yaml'
    assert cli.main(['--generate', 'sensor', '--seed', '4', '--out', str(out)]) == 0
    _assert_same_scene(scene_families.generate('sensor', 4), scene_to_dict(load_scene(str(out))))
    assert cli.main(['--generate', 'narrow', '--seed', '2']) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed == scene_families.generate('narrow', 2)


@pytest.mark.parametrize('args, message', [
    (['--generate', 'torus', '--seed', '1'], "unknown scene family 'torus'"),
    (['--generate', 'paper', '--seed', '-3'], 'non-negative integer, got -3'),
    (['--generate', 'paper', '--seed', 'x'], "--seed S, a non-negative integer, got 'x'"),
    (['--generate', 'paper'], '--seed S, a non-negative integer, got None')])
def test_cli_errors(args, message, tmp_path, capsys):
    out = tmp_path / 'scene.yaml'
    assert cli.main(args + ['--out', str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not os.path.exists(out)
