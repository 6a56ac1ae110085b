"""
Property-based fuzzing of scene loading and of every message conversion.

Every input is either accepted (and then the result is sane: finite, the right shape,
usable by the scene) or refused with the specific error of its layer: ``SceneError`` for
scene files and dicts, ``ConversionError`` for messages. Anything else (TypeError,
IndexError, a NaN slipping through, ...) fails the test. The pure functions are fuzzed
without DDS; a smaller number of malformed messages then goes over DDS to a running node,
which must stay alive, keep its last plan and report exactly the reason the pure function
gives. The number of cases run is printed at the end (``pytest -s``).
"""

import collections
import math
import os
import tempfile
import time
import warnings

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Point, PoseStamped
from hypothesis import given, HealthCheck, settings, strategies as st
from mpemda_ros import conversions as conv, resources
from mpemda_ros import scene as scene_mod
import numpy as np
import pytest
from ros_helpers import path_of, planner_in_process, status_values, wait_idle, wait_status
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray
import yaml

#: Cases run per test, by test name (printed by the last test).
CASES = collections.Counter()
FUZZ = settings(max_examples=150, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
FUZZ_SMALL = settings(FUZZ, max_examples=100)
FUZZ_DDS = settings(FUZZ, max_examples=24,
                    suppress_health_check=[HealthCheck.too_slow,
                                           HealthCheck.function_scoped_fixture])

# ------------------------------------------------------------------------- strategies
SPECIAL = [0.0, -0.0, 1.0, -1.0, 1e-300, -1e-300, 1e300, -1e300, 1e308, float('nan'),
           float('inf'), float('-inf'), 5e-324]
floats = st.one_of(st.sampled_from(SPECIAL), st.floats(-50.0, 50.0),
                   st.floats(allow_nan=True, allow_infinity=True))
json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 6, 10 ** 6), floats,
                         st.text(max_size=12))
json_values = st.recursive(json_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=10), inner, max_size=5)),
    max_leaves=20)
TYPES = ['sphere', 'cuboid', 'cylinder', 'cone', 'incomplete_cylinder', 'mesh', 'cloud']
vec3 = st.lists(floats, min_size=0, max_size=4)


def _paper_dict():
    with open(resources.default_scene_path()) as fh:
        return yaml.safe_load(fh)


PAPER = _paper_dict()


@st.composite
def obstacle_dicts(draw):
    """Draw an obstacle entry: a plausible type with random, possibly wrong, fields."""
    d = {'type': draw(st.one_of(st.sampled_from(TYPES), json_scalars))}
    for key in draw(st.sets(st.sampled_from(['name', 'radius', 'height', 'size', 'cut',
                                             'pose', 'vertices', 'faces', 'points',
                                             'inflation', 'voxel_size', 'file', 'extra']))):
        if key == 'pose':
            d[key] = draw(st.one_of(json_values, st.fixed_dictionaries(
                {}, optional={'xyz': vec3, 'rpy': vec3,
                              'quat': st.lists(floats, max_size=5)})))
        elif key in ('size',):
            d[key] = draw(st.one_of(vec3, json_values))
        elif key in ('vertices', 'points'):
            d[key] = draw(st.lists(st.lists(floats, min_size=3, max_size=3), max_size=8))
        elif key == 'faces':
            d[key] = draw(st.lists(st.lists(st.integers(-2, 9), min_size=3, max_size=3),
                                   max_size=6))
        elif key == 'name':
            d[key] = draw(st.one_of(st.text(max_size=6), json_scalars))
        elif key == 'file':
            d[key] = draw(st.one_of(st.sampled_from(['missing.stl', 'x.obj', '', 'a.xyz']),
                                    json_scalars))
        else:
            d[key] = draw(st.one_of(floats, json_values))
    return d


@st.composite
def scene_dicts(draw):
    """Draw a scene mapping: the paper scene with fields replaced, dropped or added at random."""
    d = dict(PAPER)
    for key in draw(st.sets(st.sampled_from(list(PAPER) + ['unknown']))):
        choice = draw(st.integers(0, 2))
        if choice == 0:
            d.pop(key, None)
        elif key == 'obstacles':
            d[key] = draw(st.one_of(st.lists(obstacle_dicts(), max_size=4), json_values))
        elif key == 'walls':
            d[key] = draw(st.one_of(st.lists(st.fixed_dictionaries(
                {}, optional={'point': vec3, 'normal': vec3, 'name': json_scalars,
                              'bad': json_scalars}), max_size=3), json_values))
        else:
            d[key] = draw(st.one_of(vec3, json_values))
    return d


# ------------------------------------------------------------------------- scenes
def _check_scene_outcome(call, raw=None):
    """
    Run ``call``; return the Scene or the SceneError; fail on anything else.

    Bytes that are not UTF-8 are refused with a SceneError too (checked against the decoder).
    """
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        try:
            scene = call()
        except scene_mod.SceneError as error:
            assert str(error), 'SceneError without a message'
            if 'not a UTF-8 text file' in str(error):
                assert raw is not None
                with pytest.raises(UnicodeDecodeError):
                    raw.decode('utf-8')
                CASES['load_scene: not UTF-8 (SceneError)'] += 1
            return error
    assert isinstance(scene, scene_mod.Scene)
    d = scene.distance(np.array([[0.0, 0.0, 0.0], [10.0, 1.0, -1.0], [1e3, 0.0, 0.0]]))
    assert d.shape == (3,) and not np.any(np.isnan(d))
    return scene


@FUZZ_SMALL
@given(data=st.one_of(json_values, scene_dicts()))
def test_fuzz_scene_from_dict(data, tmp_path_factory):
    CASES['scene_from_dict'] += 1
    base = str(tmp_path_factory.getbasetemp())
    _check_scene_outcome(lambda: scene_mod.scene_from_dict(data, source='<fuzz>',
                                                           base_dir=base))


def _corrupt(text, data):
    """Return ``text`` with a few random characters replaced, deleted or inserted."""
    chars = list(text)
    for _ in range(data.draw(st.integers(1, 6))):
        if not chars:
            break
        i = data.draw(st.integers(0, len(chars) - 1))
        op = data.draw(st.integers(0, 2))
        c = data.draw(st.sampled_from(list(':-[]{}#&*!|>\'"%@` \n\t,?') + ['\x00', 'x']))
        if op == 0:
            chars[i] = c
        elif op == 1:
            del chars[i]
        else:
            chars.insert(i, c)
    return ''.join(chars)


@FUZZ_SMALL
@given(data=st.data())
def test_fuzz_load_scene_yaml_text(data):
    CASES['load_scene'] += 1
    kind = data.draw(st.integers(0, 3))
    if kind == 0:
        raw = data.draw(st.text(max_size=200)).encode('utf-8', 'surrogatepass')
    elif kind == 1:
        raw = data.draw(st.binary(max_size=200))
    elif kind == 2:
        text = yaml.safe_dump(data.draw(scene_dicts()), default_flow_style=None)
        raw = _corrupt(text, data).encode('utf-8', 'surrogatepass')
    else:
        raw = yaml.safe_dump(data.draw(scene_dicts())).encode()
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, 'scene.yaml')
        with open(path, 'wb') as fh:
            fh.write(raw)
        _check_scene_outcome(lambda: scene_mod.load_scene(path), raw)


def test_load_scene_missing_and_directory(tmp_path):
    for path in (tmp_path / 'missing.yaml', tmp_path):
        with pytest.raises(scene_mod.SceneError, match='cannot read'):
            scene_mod.load_scene(str(path))


# ------------------------------------------------------------------------- markers
MARKER_TYPES = list(conv.MARKER_TYPE_NAMES) + [-1, 13, 99]
ACTIONS = [Marker.ADD, Marker.DELETE, Marker.DELETEALL, 1, -1, 7]
scale_values = st.one_of(st.sampled_from(SPECIAL + [-2.0, 0.5, 2.0]), st.floats(0.01, 5.0))


@st.composite
def quaternions(draw):
    """Draw a unit, non-unit, zero, tiny, huge or NaN quaternion as (x, y, z, w)."""
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return tuple(draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)))
    if kind == 1:
        return tuple(draw(st.lists(floats, min_size=4, max_size=4)))
    scale = draw(st.sampled_from([0.0, 1e-12, 1e-8, 3.0, 1e150, 1e300]))
    return tuple(scale * v for v in draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))


@st.composite
def markers(draw, frame=None):
    """Draw a Marker of any type and action with random scale, pose, points and frame."""
    m = Marker()
    m.header.frame_id = frame or draw(st.sampled_from(['world', 'world', 'world', 'map', '']))
    m.ns = draw(st.sampled_from(['a', 'b', '', 'fuzz']))
    m.id = draw(st.integers(-3, 3))
    m.type = draw(st.sampled_from(MARKER_TYPES))
    m.action = draw(st.sampled_from(ACTIONS))
    m.scale.x, m.scale.y, m.scale.z = (draw(scale_values) for _ in range(3))
    if draw(st.booleans()):
        v = draw(scale_values)
        m.scale.x = m.scale.y = m.scale.z = v
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (
        draw(st.one_of(st.floats(-30, 30), floats)) for _ in range(3))
    q = draw(quaternions())
    m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = q
    if m.type == Marker.TRIANGLE_LIST or draw(st.integers(0, 4)) == 0:
        count = draw(st.sampled_from([0, 1, 2, 3, 4, 6, 9, 12]))
        corners = draw(st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2),
                                          st.floats(-2, 2)), min_size=count, max_size=count))
        if corners and draw(st.integers(0, 3)) == 0:
            corners[0] = (draw(floats), 0.0, 0.0)
        m.points = [Point(x=x, y=y, z=z) for x, y, z in corners]
    return m


def _check_obstacle(obstacle):
    """Check that an accepted marker gives an obstacle whose distance is defined (no NaN)."""
    d = obstacle.distance(np.array([[0.0, 0.0, 0.0], [5.0, -3.0, 2.0]]))
    assert d.shape == (2,) and not np.any(np.isnan(d)), (obstacle, d)


@FUZZ
@given(marker=markers())
def test_fuzz_marker_to_obstacle(marker):
    CASES['marker_to_obstacle'] += 1
    try:
        obstacle, notes = conv.marker_to_obstacle(marker, 'world')
    except conv.ConversionError as error:
        assert str(error).startswith('marker %s/%d' % (marker.ns, marker.id)), str(error)
        return
    assert marker.header.frame_id == 'world'
    assert marker.type in (Marker.CUBE, Marker.SPHERE, Marker.CYLINDER, Marker.TRIANGLE_LIST)
    scale = [marker.scale.x, marker.scale.y, marker.scale.z]
    assert all(math.isfinite(v) and v > 0 for v in scale)
    assert all(isinstance(n, str) and n for n in notes)
    _check_obstacle(obstacle)


@FUZZ
@given(batch=st.lists(markers(), max_size=6), keep=st.booleans())
def test_fuzz_apply_marker_array(batch, keep):
    CASES['apply_marker_array'] += 1
    current = {}
    if keep:
        current[('a', 1)] = scene_mod.Sphere(radius=0.5, pose=scene_mod.Pose.identity(),
                                             name='a/1')
    before = dict(current)
    result, notes = conv.apply_marker_array(current, MarkerArray(markers=batch), 'world')
    assert current == before, 'the input mapping must not be modified'
    assert all(isinstance(n, str) and n for n in notes)
    for key, obstacle in result.items():
        assert isinstance(key, tuple) and len(key) == 2
        _check_obstacle(obstacle)
    # Replay: what is left is what the actions say (DELETEALL clears earlier markers).
    expected = set(before)
    for m in batch:
        key = (m.ns, m.id)
        if m.action == Marker.DELETEALL:
            expected.clear()
        elif m.action == Marker.DELETE:
            expected.discard(key)
        elif m.action == Marker.ADD:
            try:
                conv.marker_to_obstacle(m, 'world')
                expected.add(key)
            except conv.ConversionError:
                pass
    assert set(result) == expected


@st.composite
def obstacles(draw):
    """Draw a random Sphere, Cuboid or Cylinder at a random rigid pose."""
    xyz = draw(st.lists(st.floats(-20, 20), min_size=3, max_size=3))
    rpy = draw(st.lists(st.floats(-math.pi, math.pi), min_size=3, max_size=3))
    pose = scene_mod.Pose.from_xyz_rpy(xyz, rpy)
    size = st.floats(0.05, 5.0)
    kind = draw(st.integers(0, 2))
    if kind == 0:
        return scene_mod.Sphere(radius=draw(size), pose=pose, name='s')
    if kind == 1:
        return scene_mod.Cuboid(size=tuple(draw(size) for _ in range(3)), pose=pose, name='c')
    return scene_mod.Cylinder(radius=draw(size), height=draw(size), pose=pose, name='y')


@FUZZ_SMALL
@given(obstacle=obstacles(), seed=st.integers(0, 2 ** 16))
def test_fuzz_obstacle_marker_round_trip(obstacle, seed):
    CASES['obstacle_marker_round_trip'] += 1
    marker = conv.obstacle_to_marker(obstacle, 3, 'world')
    back, notes = conv.marker_to_obstacle(marker, 'world')
    assert type(back) is type(obstacle) and not notes
    points = np.random.default_rng(seed).uniform(-25, 25, size=(20, 3))
    assert np.allclose(back.distance(points), obstacle.distance(points), atol=1e-6)


# ------------------------------------------------------------------------- poses, goals
@FUZZ
@given(q=quaternions())
def test_fuzz_quaternion_to_matrix(q):
    CASES['quaternion_to_matrix'] += 1
    try:
        r = conv.quaternion_to_matrix(q)
    except conv.ConversionError as error:
        assert 'invalid orientation quaternion' in str(error)
        assert not all(math.isfinite(v) for v in q) or np.linalg.norm(q) < 1e-6 or \
            not math.isfinite(float(np.linalg.norm(q)))
        return
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-9)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-9)
    # The pose built from it is a valid scene pose.
    scene_mod.Pose.from_xyz_quat([0.0, 0.0, 0.0], q)


def goal_messages():
    """Return a strategy of PoseStamped goals with random frames, positions and quaternions."""
    @st.composite
    def build(draw):
        msg = PoseStamped(header=Header(frame_id=draw(st.sampled_from(['world', 'map', '']))))
        p = msg.pose.position
        p.x, p.y, p.z = (draw(st.one_of(st.floats(-30, 30), floats)) for _ in range(3))
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = draw(quaternions())
        return msg
    return build()


@FUZZ
@given(msg=goal_messages(), use_orientation=st.booleans())
def test_fuzz_goal_from_pose_stamped(msg, use_orientation):
    CASES['goal_from_pose_stamped'] += 1
    try:
        goal, direction = conv.goal_from_pose_stamped(msg, 'world', use_orientation)
    except conv.ConversionError as error:
        assert str(error).startswith('goal_pose'), str(error)
        return
    assert msg.header.frame_id == 'world'
    assert goal.shape == (3,) and np.all(np.isfinite(goal))
    if use_orientation:
        assert direction.shape == (3,) and np.linalg.norm(direction) == pytest.approx(1.0)
    else:
        assert direction is None


# ------------------------------------------------------------------------- point clouds
DATATYPES = list(range(0, 10))


@st.composite
def clouds(draw):
    """PointCloud2 messages: valid ones mutated, or wholly random layouts and data."""
    if draw(st.booleans()):
        count = draw(st.integers(0, 20))
        points = draw(st.lists(st.tuples(floats, floats, floats), min_size=count,
                               max_size=count))
        dtype = draw(st.sampled_from(['f4', 'f8']))
        size = 4 if dtype == 'f4' else 8
        msg = conv.xyz_to_pointcloud2(np.array(points, float).reshape(-1, 3), 'world',
                                      dtype=dtype,
                                      point_step=3 * size + draw(st.sampled_from([0, 0, 4])),
                                      big_endian=draw(st.booleans()))
        mutation = draw(st.sampled_from(['none', 'width', 'height', 'point_step', 'row_step',
                                         'data', 'endian', 'field', 'frame']))
        if mutation == 'width':
            msg.width = draw(st.integers(0, 2 ** 31))
        elif mutation == 'height':
            msg.height = draw(st.integers(0, 40))
        elif mutation == 'point_step':
            msg.point_step = draw(st.integers(0, 64))
        elif mutation == 'row_step':
            msg.row_step = draw(st.integers(0, 4096))
        elif mutation == 'data':
            cut = draw(st.integers(0, len(msg.data)))
            msg.data = bytes(msg.data[:cut]) + draw(st.binary(max_size=16))
        elif mutation == 'endian':
            msg.is_bigendian = not msg.is_bigendian
        elif mutation == 'field':
            i = draw(st.integers(0, 2))
            f = msg.fields[i]
            what = draw(st.integers(0, 3))
            if what == 0:
                f.name = draw(st.sampled_from(['', 'X', 'intensity', 'rgb']))
            elif what == 1:
                f.offset = draw(st.integers(0, 80))
            elif what == 2:
                f.datatype = draw(st.sampled_from(DATATYPES))
            else:
                f.count = draw(st.integers(0, 4))
        elif mutation == 'frame':
            msg.header.frame_id = 'map'
        return msg
    msg = PointCloud2(header=Header(frame_id='world'))
    names = draw(st.lists(st.sampled_from(['x', 'y', 'z', 'intensity', '', 'x']), max_size=5))
    msg.fields = [PointField(name=n, offset=draw(st.integers(0, 40)),
                             datatype=draw(st.sampled_from(DATATYPES)),
                             count=draw(st.integers(0, 2))) for n in names]
    msg.height = draw(st.integers(0, 4))
    msg.width = draw(st.integers(0, 30))
    msg.point_step = draw(st.integers(0, 48))
    msg.row_step = draw(st.integers(0, 1500))
    msg.is_bigendian = draw(st.booleans())
    msg.data = draw(st.binary(max_size=1500))
    return msg


@FUZZ
@given(msg=clouds())
def test_fuzz_pointcloud2_to_xyz(msg):
    CASES['pointcloud2_to_xyz'] += 1
    try:
        points, dropped = conv.pointcloud2_to_xyz(msg, 'world')
    except conv.ConversionError as error:
        assert str(error).startswith('obstacle_cloud'), str(error)
        return
    assert points.ndim == 2 and points.shape[1] == 3 and np.all(np.isfinite(points))
    assert len(points) + dropped == msg.width * msg.height
    if len(points):  # the node makes a PointCloud obstacle of it
        _check_obstacle(scene_mod.PointCloud(points=points, inflation=0.1, name='c'))


@FUZZ_SMALL
@given(points=st.lists(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6),
                                 st.floats(-1e6, 1e6)), max_size=30),
       dtype=st.sampled_from(['f4', 'f8']), pad=st.sampled_from([0, 4, 8]),
       big_endian=st.booleans())
def test_fuzz_pointcloud2_round_trip(points, dtype, pad, big_endian):
    CASES['pointcloud2_round_trip'] += 1
    a = np.array(points, float).reshape(-1, 3)
    size = 4 if dtype == 'f4' else 8
    msg = conv.xyz_to_pointcloud2(a, 'world', dtype=dtype, point_step=3 * size + pad,
                                  big_endian=big_endian)
    back, dropped = conv.pointcloud2_to_xyz(msg, 'world')
    assert dropped == 0
    assert np.allclose(back, a.astype(dtype), rtol=1e-6 if dtype == 'f4' else 0.0)


# ------------------------------------------------------------------------- publications
@FUZZ_SMALL
@given(path=st.lists(st.tuples(st.floats(-100, 100), st.floats(-100, 100),
                               st.floats(-100, 100)), max_size=12),
       frame=st.sampled_from(['world', 'odom']))
def test_fuzz_path_round_trip(path, frame):
    CASES['path_round_trip'] += 1
    a = np.array(path, float).reshape(-1, 3)
    msg = conv.path_to_msg(a, frame)
    assert msg.header.frame_id == frame and len(msg.poses) == len(a)
    assert np.allclose(conv.path_from_msg(msg), a)
    for pose in msg.poses:
        q = pose.pose.orientation
        assert np.linalg.norm([q.x, q.y, q.z, q.w]) == pytest.approx(1.0)


@FUZZ_SMALL
@given(frames=st.integers(1, 8), links=st.integers(1, 5), cables=st.integers(1, 4),
       seed=st.integers(0, 2 ** 16))
def test_fuzz_trajectory_setpoint_cable_messages(frames, links, cables, seed):
    CASES['trajectory_setpoint_cable_messages'] += 1
    rng = np.random.default_rng(seed)
    names = ['base_feed'] + ['link%d_%s' % (i, a) for i in range(1, links + 1)
                             for a in ('yaw', 'pitch')]
    positions = rng.uniform(-1, 1, size=(frames, len(names)))
    times = np.sort(rng.uniform(0, 10, size=frames))
    if frames > 2:
        times[1] = times[0]  # two points at the same time
    traj = conv.joint_trajectory_msg(names, positions, times, 'world')
    assert len(traj.points) == frames
    for point, row, t in zip(traj.points, positions, times):
        assert np.allclose(point.positions, row)
        assert all(math.isfinite(v) for v in point.velocities)
        assert point.time_from_start.sec + 1e-9 * point.time_from_start.nanosec == \
            pytest.approx(t, abs=1e-9)
    state = conv.joint_state_msg(names, positions[0])
    assert list(state.name) == names and np.allclose(state.position, positions[0])
    disp = rng.normal(size=(links, cables))
    msg = conv.cable_commands_msg(disp)
    assert [d.size for d in msg.layout.dim] == [links, cables]
    assert np.allclose(np.reshape(msg.data, (links, cables)), disp)


@FUZZ_SMALL
@given(level=st.sampled_from(['OK', 'WARN', 'ERROR', 'STALE']), message=st.text(max_size=30),
       values=st.dictionaries(st.text(max_size=8), json_scalars, max_size=6))
def test_fuzz_diagnostics_message(level, message, values):
    CASES['diagnostics_msg'] += 1
    msg = conv.diagnostics_msg(level, message, values)
    assert msg.status[0].message == message
    assert set(conv.diagnostics_values(msg)) == set(values)


# ------------------------------------------------------------------------- over DDS
@pytest.fixture(scope='module')
def ros():
    """Yield (planner node, client) on the session's domain."""
    with planner_in_process() as pair:
        yield pair


def _malformed_input(draw):
    """Return (send(client), expected reason) of a message the node must refuse."""
    kind = draw(st.sampled_from(['goal', 'markers', 'cloud']))
    if kind == 'goal':
        msg = draw(goal_messages().filter(lambda m: _refused_goal(m) is not None))
        return (lambda c: c.goal_pub.publish(msg)), _refused_goal(msg)
    if kind == 'markers':
        batch = draw(st.lists(markers().filter(lambda m: m.action == Marker.ADD and
                                               _refused_marker(m) is not None),
                              min_size=1, max_size=3))
        reasons = [_refused_marker(m) for m in batch]
        return (lambda c: c.obstacles_pub.publish(MarkerArray(markers=batch))), reasons[-1]
    msg = draw(clouds().filter(lambda m: _refused_cloud(m) is not None))
    return (lambda c: c.cloud_pub.publish(msg)), _refused_cloud(msg)


def _refused_goal(msg):
    try:
        conv.goal_from_pose_stamped(msg, 'world', False)
    except conv.ConversionError as error:
        return str(error)
    return None


def _refused_marker(marker):
    try:
        conv.marker_to_obstacle(marker, 'world')
    except conv.ConversionError as error:
        return str(error)
    return None


def _refused_cloud(msg):
    try:
        points, dropped = conv.pointcloud2_to_xyz(msg, 'world')
    except conv.ConversionError as error:
        return str(error)
    if len(points) == 0:
        return 'empty cloud (%d points, %d non-finite); the previous cloud is kept' % (
            msg.width * msg.height, dropped)
    return None


@FUZZ_DDS
@given(data=st.data())
def test_fuzz_malformed_messages_over_dds(ros, data):
    planner, client = ros
    CASES['malformed_over_dds'] += 1
    send, reason = _malformed_input(data.draw)
    assert wait_idle(planner)
    before = path_of(client.latest('path'))
    paths, diag = client.count('path'), client.count('diagnostics')
    send(client)
    status = wait_status(client, diag, lambda s: status_values(s).get('input_warning') ==
                         reason)
    assert status is not None, 'no diagnostics with input_warning %r' % reason
    assert status.level == DiagnosticStatus.WARN
    assert status_values(status)['plan_published'] == 'True'
    time.sleep(0.05)
    assert planner.worker_alive()
    assert client.count('path') == paths
    assert np.allclose(path_of(client.latest('path')), before)


def test_zz_fuzz_case_count():
    """Print the number of fuzz cases run (``pytest -s``); each fuzz test really ran."""
    total = sum(CASES.values())
    lines = ['fuzz cases: %d in total' % total] + [
        '  %-36s %5d' % (name, count) for name, count in sorted(CASES.items())]
    print('\n' + '\n'.join(lines))
    if not CASES:
        pytest.skip('no fuzz test ran in this session')
    minimum = {'malformed_over_dds': 10}
    for name, count in CASES.items():
        if ':' not in name:  # sub-counts (e.g. non-UTF-8 files) have no minimum
            assert count >= minimum.get(name, 90), (name, count)
