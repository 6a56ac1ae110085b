"""Unit tests of mpemda_ros.conversions: messages <-> domain objects, no DDS needed."""

import math

from geometry_msgs.msg import Point, PoseStamped
from mpemda_ros import conversions as conv
from mpemda_ros import scene as scene_mod
import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from visualization_msgs.msg import Marker, MarkerArray


def _quat_z(angle):
    return [0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)]


def _marker(kind, ns='obs', mid=0, xyz=(0.0, 0.0, 0.0), quat=(0.0, 0.0, 0.0, 1.0),
            scale=(1.0, 1.0, 1.0), frame='world', action=Marker.ADD):
    m = Marker(header=Header(frame_id=frame), ns=ns, id=mid, type=kind, action=action)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = xyz
    (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
     m.pose.orientation.w) = quat
    m.scale.x, m.scale.y, m.scale.z = scale
    return m


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(20, 4)):
        q /= np.linalg.norm(q)
        r = conv.quaternion_to_matrix(q)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
        q2 = np.array(conv.matrix_to_quaternion(r))
        assert np.allclose(q2, q, atol=1e-9) or np.allclose(q2, -q, atol=1e-9)


@pytest.mark.parametrize('quat', [(0, 0, 0, 0), (float('nan'), 0, 0, 1), (0, 0, 0, math.inf)])
def test_bad_quaternion_rejected(quat):
    with pytest.raises(conv.ConversionError):
        conv.quaternion_to_matrix(quat)


def test_goal_pose_position_and_direction():
    msg = PoseStamped(header=Header(frame_id='world'))
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = 20.0, 1.0, -0.5
    (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
     msg.pose.orientation.w) = _quat_z(math.pi / 2)
    goal, direction = conv.goal_from_pose_stamped(msg, 'world', use_orientation=False)
    assert np.allclose(goal, [20, 1, -0.5]) and direction is None
    goal, direction = conv.goal_from_pose_stamped(msg, 'world', use_orientation=True)
    assert np.allclose(direction, [0, 1, 0], atol=1e-12)


def test_goal_pose_rejections_name_the_problem():
    msg = PoseStamped(header=Header(frame_id='map'))
    with pytest.raises(conv.ConversionError, match="'map'.*'world'"):
        conv.goal_from_pose_stamped(msg, 'world', False)
    msg.header.frame_id = 'world'
    msg.pose.position.x = float('nan')
    with pytest.raises(conv.ConversionError, match='non-finite'):
        conv.goal_from_pose_stamped(msg, 'world', False)
    msg.pose.position.x = 1.0
    msg.pose.orientation.w = 0.0
    with pytest.raises(conv.ConversionError, match='quaternion'):
        conv.goal_from_pose_stamped(msg, 'world', True)


def test_cube_marker_is_cuboid_with_full_extents():
    m = _marker(Marker.CUBE, xyz=(5, 1, 0), scale=(2, 1, 0.5))
    obstacle, warnings = conv.marker_to_obstacle(m, 'world')
    assert isinstance(obstacle, scene_mod.Cuboid) and not warnings
    d = obstacle.distance(np.array([[5, 1, 0], [7, 1, 0], [5, 1, 1.25]], float))
    assert np.allclose(d, [0.0, 1.0, 1.0])


def test_sphere_marker_scale_is_diameter_and_nonuniform_is_bounded():
    obstacle, warnings = conv.marker_to_obstacle(_marker(Marker.SPHERE, scale=(2, 2, 2)),
                                                 'world')
    assert isinstance(obstacle, scene_mod.Sphere) and obstacle.radius == pytest.approx(1.0)
    assert not warnings
    obstacle, warnings = conv.marker_to_obstacle(_marker(Marker.SPHERE, scale=(2, 1, 3)),
                                                 'world')
    assert obstacle.radius == pytest.approx(1.5) and 'bounding sphere' in warnings[0]


def test_cylinder_marker_is_centred_in_rviz():
    # Rotated 90 deg about y: the axis lies along world x, centred at (10, 0, 0).
    s = math.sin(math.pi / 4)
    m = _marker(Marker.CYLINDER, xyz=(10, 0, 0), quat=(0, s, 0, s), scale=(1, 1, 4))
    obstacle, _ = conv.marker_to_obstacle(m, 'world')
    assert isinstance(obstacle, scene_mod.Cylinder)
    assert obstacle.height == pytest.approx(4.0) and obstacle.radius == pytest.approx(0.5)
    d = obstacle.distance(np.array([[8.0, 0, 0], [12.0, 0, 0], [7.0, 0, 0], [13.0, 0, 0],
                                    [10.0, 1.5, 0]]))
    assert np.allclose(d, [0.0, 0.0, 1.0, 1.0, 1.0], atol=1e-9)


def _cube_triangles(half=1.0):
    corners = np.array([[x, y, z] for x in (-half, half) for y in (-half, half)
                        for z in (-half, half)])
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return [Point(x=float(c[0]), y=float(c[1]), z=float(c[2]))
            for f in faces for c in corners[list(f)]]


def test_triangle_list_marker_is_closed_mesh():
    m = _marker(Marker.TRIANGLE_LIST, xyz=(3, 0, 0), scale=(1, 1, 1))
    m.points = _cube_triangles()
    obstacle, _ = conv.marker_to_obstacle(m, 'world')
    assert isinstance(obstacle, scene_mod.TriangleMesh)
    assert len(obstacle.vertices) == 8
    d = obstacle.distance(np.array([[3.0, 0, 0], [5.0, 0, 0]]))
    assert np.allclose(d, [0.0, 1.0], atol=1e-9)
    m.points = m.points[:4]
    with pytest.raises(conv.ConversionError, match='multiple of 3'):
        conv.marker_to_obstacle(m, 'world')


@pytest.mark.parametrize('kind, name', [
    (Marker.ARROW, 'ARROW'), (Marker.TEXT_VIEW_FACING, 'TEXT_VIEW_FACING'),
    (Marker.MESH_RESOURCE, 'MESH_RESOURCE')])
def test_unsupported_marker_type_named(kind, name):
    with pytest.raises(conv.ConversionError, match=name):
        conv.marker_to_obstacle(_marker(kind), 'world')


def test_marker_bad_values_rejected():
    with pytest.raises(conv.ConversionError, match='scale'):
        conv.marker_to_obstacle(_marker(Marker.CUBE, scale=(1, float('nan'), 1)), 'world')
    with pytest.raises(conv.ConversionError, match='scale'):
        conv.marker_to_obstacle(_marker(Marker.CUBE, scale=(1, 0, 1)), 'world')
    with pytest.raises(conv.ConversionError, match='non-finite'):
        conv.marker_to_obstacle(_marker(Marker.CUBE, xyz=(math.inf, 0, 0)), 'world')
    with pytest.raises(conv.ConversionError, match="'odom'.*'world'"):
        conv.marker_to_obstacle(_marker(Marker.CUBE, frame='odom'), 'world')


@pytest.mark.parametrize('kind', [Marker.CUBE, Marker.SPHERE, Marker.CYLINDER,
                                  Marker.TRIANGLE_LIST])
def test_marker_beyond_the_coordinate_bound_is_rejected_and_within_it_has_distances(kind):
    # Found by test_fuzz: a mesh at z = 1.7e308 was accepted and gave NaN distances.
    points = _cube_triangles() if kind == Marker.TRIANGLE_LIST else []
    far = _marker(kind, xyz=(0, 0, 1.7e308))
    far.points = points
    with pytest.raises(conv.ConversionError, match='marker obs/0 .*beyond 1e\\+06 m'):
        conv.marker_to_obstacle(far, 'world')
    big = _marker(kind, scale=(2e6, 2e6, 2e6))
    big.points = points
    with pytest.raises(conv.ConversionError, match='beyond 1e\\+06 m'):
        conv.marker_to_obstacle(big, 'world')
    edge = _marker(kind, xyz=(0, 0, 0.9e6), scale=(2, 2, 2))
    edge.points = points
    obstacle, _ = conv.marker_to_obstacle(edge, 'world')
    d = obstacle.distance(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.9e6]]))
    # The centre is inside (<= 0) and the origin about 0.9e6 - 1 (or -2 for the mesh's
    # scaled half-width 2) away: finite, no NaN.
    assert np.all(np.isfinite(d)) and d[1] <= 0.0 < d[0]
    assert d[0] == pytest.approx(0.9e6 - 2.0, abs=1.5)


@pytest.mark.parametrize('kind', [Marker.SPHERE, Marker.CYLINDER])
def test_marker_whose_radius_underflows_is_rejected_by_name(kind):
    # A positive subnormal scale passes the scale check, but its half is 0: the scene's
    # reason must come back as a ConversionError naming the marker (found by test_fuzz).
    tiny = 5e-324
    with pytest.raises(conv.ConversionError, match='marker obs/0 .*radius'):
        conv.marker_to_obstacle(_marker(kind, scale=(tiny, tiny, tiny)), 'world')


def test_marker_array_add_modify_delete_deleteall():
    state, warnings = conv.apply_marker_array({}, MarkerArray(markers=[
        _marker(Marker.CUBE, mid=0), _marker(Marker.SPHERE, mid=1),
        _marker(Marker.ARROW, mid=2)]), 'world')
    assert set(state) == {('obs', 0), ('obs', 1)} and 'ARROW' in warnings[0]
    state, _ = conv.apply_marker_array(state, MarkerArray(markers=[
        _marker(Marker.SPHERE, mid=0, scale=(4, 4, 4))]), 'world')
    assert isinstance(state[('obs', 0)], scene_mod.Sphere)
    state, _ = conv.apply_marker_array(state, MarkerArray(markers=[
        _marker(Marker.CUBE, mid=1, action=Marker.DELETE, frame='')]), 'world')
    assert set(state) == {('obs', 0)}
    state, _ = conv.apply_marker_array(state, MarkerArray(markers=[
        _marker(Marker.CUBE, mid=0, action=Marker.DELETEALL, frame=''),
        _marker(Marker.CUBE, ns='b', mid=7)]), 'world')
    assert set(state) == {('b', 7)}


@pytest.mark.parametrize('dtype', ['f4', 'f8'])
@pytest.mark.parametrize('big_endian', [False, True])
@pytest.mark.parametrize('point_step', [None, 32])
def test_cloud_round_trip(dtype, big_endian, point_step):
    points = np.array([[1.0, 2.0, 3.0], [-1.5, 0.25, 8.0], [0.0, 0.0, 0.0]])
    msg = conv.xyz_to_pointcloud2(points, 'world', dtype=dtype, point_step=point_step,
                                  big_endian=big_endian)
    out, dropped = conv.pointcloud2_to_xyz(msg, 'world')
    assert dropped == 0 and np.allclose(out, points)


def test_cloud_nan_dropped_and_organised_padded_rows():
    points = np.arange(24, dtype=float).reshape(8, 3)
    points[3, 1] = np.nan
    flat = conv.xyz_to_pointcloud2(points, 'world', point_step=16)
    # Re-pack as an organised 2 x 4 cloud with 8 padding bytes per row.
    data = bytes(flat.data)
    rows = [data[:64] + b'\0' * 8, data[64:] + b'\0' * 8]
    flat.height, flat.width, flat.row_step = 2, 4, 72
    flat.data = b''.join(rows)
    out, dropped = conv.pointcloud2_to_xyz(flat, 'world')
    assert dropped == 1 and len(out) == 7
    assert np.allclose(out, np.delete(points, 3, axis=0))


def test_cloud_extra_fields_any_order():
    # Fields z, intensity, x, y at odd offsets, point_step 20.
    msg = PointCloud2(header=Header(frame_id='world'), height=1, width=2, point_step=20,
                      row_step=40, is_bigendian=False)
    msg.fields = [PointField(name='z', offset=0, datatype=PointField.FLOAT32, count=1),
                  PointField(name='intensity', offset=4, datatype=PointField.FLOAT32,
                             count=1),
                  PointField(name='x', offset=8, datatype=PointField.FLOAT32, count=1),
                  PointField(name='y', offset=16, datatype=PointField.FLOAT32, count=1)]
    rec = np.zeros(2, dtype=np.dtype({'names': ['z', 'i', 'x', 'y'],
                                      'formats': ['<f4'] * 4, 'offsets': [0, 4, 8, 16],
                                      'itemsize': 20}))
    rec['x'], rec['y'], rec['z'] = [1, 2], [3, 4], [5, 6]
    msg.data = rec.tobytes()
    out, _ = conv.pointcloud2_to_xyz(msg, 'world')
    assert np.allclose(out, [[1, 3, 5], [2, 4, 6]])


def test_cloud_malformed_rejected():
    msg = conv.xyz_to_pointcloud2(np.ones((4, 3)), 'world')
    short = conv.xyz_to_pointcloud2(np.ones((4, 3)), 'world')
    short.data = bytes(short.data)[:20]
    with pytest.raises(conv.ConversionError, match='bytes'):
        conv.pointcloud2_to_xyz(short, 'world')
    nofield = conv.xyz_to_pointcloud2(np.ones((4, 3)), 'world')
    nofield.fields = nofield.fields[:2]
    with pytest.raises(conv.ConversionError, match='lacks field'):
        conv.pointcloud2_to_xyz(nofield, 'world')
    ints = conv.xyz_to_pointcloud2(np.ones((4, 3)), 'world')
    ints.fields[0].datatype = PointField.INT32
    with pytest.raises(conv.ConversionError, match='datatype'):
        conv.pointcloud2_to_xyz(ints, 'world')
    beyond = conv.xyz_to_pointcloud2(np.ones((4, 3)), 'world')
    beyond.fields[2].offset = 10
    with pytest.raises(conv.ConversionError, match='point_step'):
        conv.pointcloud2_to_xyz(beyond, 'world')
    with pytest.raises(conv.ConversionError, match="'world'.*'map'"):
        conv.pointcloud2_to_xyz(msg, 'map')
    empty, dropped = conv.pointcloud2_to_xyz(conv.xyz_to_pointcloud2(np.zeros((0, 3)),
                                                                     'world'), 'world')
    assert empty.shape == (0, 3) and dropped == 0


def test_big_cloud_is_fast():
    import time
    points = np.random.default_rng(0).normal(size=(200000, 3))
    msg = conv.xyz_to_pointcloud2(points, 'world')
    started = time.perf_counter()
    out, _ = conv.pointcloud2_to_xyz(msg, 'world')
    assert time.perf_counter() - started < 0.5
    assert np.allclose(out, points.astype(np.float32))


def test_path_message_round_trip_and_orientation():
    path = np.array([[0.0, 0, 0], [7, 0, 0], [8, 1, 0], [8, 1, 2]])
    msg = conv.path_to_msg(path, 'world')
    assert msg.header.frame_id == 'world' and len(msg.poses) == 4
    assert np.allclose(conv.path_from_msg(msg), path)
    q = msg.poses[1].pose.orientation
    x_axis = conv.quaternion_to_matrix([q.x, q.y, q.z, q.w])[:, 0]
    assert np.allclose(x_axis, np.array([1, 1, 0]) / math.sqrt(2))


@pytest.mark.parametrize('fast', [True, False])
def test_path_message_equals_constructor_built_message(monkeypatch, fast):
    from geometry_msgs.msg import Pose, Quaternion
    from nav_msgs.msg import Path
    from rclpy.serialization import deserialize_message, serialize_message
    monkeypatch.setattr(conv, '_FAST_POSES', fast and conv._FAST_POSES)
    rng = np.random.default_rng(5)
    path = np.concatenate([[[0.0, 0, 0], [7, 0, 0], [7, 0, 0]], rng.normal(size=(20, 3))])
    stamp = conv.Time(sec=12, nanosec=345)
    msg = conv.path_to_msg(path, 'world', stamp)
    # The truth: constructors, and each orientation from rotation_x_to of the tangent.
    tangents = np.vstack([np.diff(path, axis=0), path[-1:] - path[-2:-1]])
    truth = Path()
    truth.header.frame_id, truth.header.stamp = 'world', stamp
    for p, t in zip(path, tangents):
        q = conv.matrix_to_quaternion(conv.rotation_x_to(t))
        truth.poses.append(PoseStamped(header=truth.header, pose=Pose(
            position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))))
    assert len(msg.poses) == len(truth.poses)
    for got, want in zip(msg.poses, truth.poses):
        assert got.header == want.header and got.pose.position == want.pose.position
        a = [got.pose.orientation.x, got.pose.orientation.y, got.pose.orientation.z,
             got.pose.orientation.w]
        b = [want.pose.orientation.x, want.pose.orientation.y, want.pose.orientation.z,
             want.pose.orientation.w]
        assert all(type(v) is float for v in a)
        assert np.allclose(a, b, atol=1e-12) or np.allclose(a, -np.array(b), atol=1e-12)
    back = deserialize_message(serialize_message(msg), Path)
    assert back == msg and np.array_equal(conv.path_from_msg(back), path)
    msg.poses[0].pose.position.x = 1.0  # still an ordinary, checked message


def test_short_and_long_paths_get_the_same_orientations(monkeypatch):
    # Short paths are oriented in plain Python, long ones with numpy: the same poses.
    rng = np.random.default_rng(8)
    path = np.concatenate([[[0.0, 0, 0], [7, 0, 0], [7, 0, 0], [7, 0, 1], [7, 0.05, 2]],
                           np.cumsum(rng.normal(size=(30, 3)), axis=0)])
    short = conv.path_to_msg(path, 'world')
    monkeypatch.setattr(conv, '_PYTHON_POSES', 0)
    long = conv.path_to_msg(path, 'world')
    for a, b in zip(short.poses, long.poses):
        qa, qb = a.pose.orientation, b.pose.orientation
        assert np.allclose([qa.x, qa.y, qa.z, qa.w], [qb.x, qb.y, qb.z, qb.w], atol=1e-14)
        assert a.pose.position == b.pose.position
    for direction in list(rng.normal(size=(50, 3))) + [[0, 0, 1], [0, 0, -2], [0, 0.1, 0.95],
                                                       [0, 0, 0], [1e-13, 0, 0],
                                                       [np.nan, 0, 0]]:
        rows = conv._rotation_x_to_rows([float(v) for v in direction])
        np.testing.assert_allclose(rows, conv.rotation_x_to(np.asarray(direction, float)),
                                   atol=1e-15)
    single = conv.path_to_msg(np.array([[1.0, 2.0, 3.0]]), 'world')
    assert len(single.poses) == 1 and single.poses[0].pose.orientation.w == 1.0


def test_trajectory_message_times_and_velocities():
    names = ['base_feed', 'link1_yaw', 'link1_pitch']
    positions = np.array([[0.0, 0, 0], [0.5, 0.1, 0], [1.0, 0.2, 0]])
    times = np.array([0.0, 1.0, 2.0])
    msg = conv.joint_trajectory_msg(names, positions, times, 'world')
    assert msg.joint_names == names and len(msg.points) == 3
    t = [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in msg.points]
    assert np.allclose(t, times)
    assert np.allclose(msg.points[1].velocities, [0.5, 0.1, 0.0])


def _trajectory_by_constructors(names, positions, times):
    """Return the truth: every point made by the message constructors from Python floats."""
    dt = np.gradient(times)
    velocities = np.gradient(positions, axis=0) / np.where(dt > 0, dt, np.inf)[:, None]
    msg = JointTrajectory(joint_names=list(names))
    msg.header.frame_id = 'world'
    msg.points = [JointTrajectoryPoint(positions=[float(v) for v in p],
                                       velocities=[float(v) for v in v_],
                                       time_from_start=conv.duration_from_seconds(t))
                  for p, v_, t in zip(positions.tolist(), velocities.tolist(), times.tolist())]
    return msg


@pytest.mark.parametrize('fast', [True, False])
def test_joint_trajectory_equals_constructor_built_message(monkeypatch, fast):
    # The points are filled slot by slot when the generated classes allow it; the message
    # must equal (and serialize as) the one the constructors build, and stay a valid message.
    from rclpy.serialization import deserialize_message, serialize_message
    monkeypatch.setattr(conv, '_FAST_POINTS', fast and conv._FAST_POINTS)
    rng = np.random.default_rng(3)
    names = ['base_feed'] + ['j%d' % i for i in range(6)]
    positions = rng.normal(size=(40, 7))
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.0, 0.2, 39))])
    times[5] = times[4]  # two points at one time: velocity 0 there
    times[-1] = 1.9999999995  # rounds up to a whole second
    msg = conv.joint_trajectory_msg(names, positions, times, 'world')
    truth = _trajectory_by_constructors(names, positions, times)
    assert msg == truth
    data = serialize_message(msg)
    # The same length, and the same message back (CDR's alignment padding is not zeroed by
    # the serializer: the bytes of two serializations of one message may differ there).
    assert len(data) == len(serialize_message(truth))
    back = deserialize_message(data, JointTrajectory)
    assert back == truth and back.points[-1].time_from_start.sec == 2
    assert list(back.points[7].accelerations) == [] and list(back.points[7].effort) == []
    back.points[0].positions[0] = 1.5  # the arrays are ordinary float64 arrays
    msg.points[0].positions = [1.0] * 7


def test_duration_conversion():
    d = conv.duration_from_seconds(2.75)
    assert (d.sec, d.nanosec) == (2, 750000000)
    assert conv.duration_from_seconds(-1.0).sec == 0


def test_cable_layout():
    disp = np.arange(24, dtype=float).reshape(8, 3)
    msg = conv.cable_commands_msg(disp)
    assert [d.label for d in msg.layout.dim] == ['link', 'cable']
    assert [d.size for d in msg.layout.dim] == [8, 3]
    assert [d.stride for d in msg.layout.dim] == [24, 3]
    assert np.allclose(np.array(msg.data).reshape(8, 3), disp)


def test_diagnostics_message():
    values = {'J': 0.04231234567, 'n': None, 'variant': 'ES3'}
    msg = conv.diagnostics_msg('WARN', 'goal rejected', values)
    assert msg.status[0].level == msg.status[0].WARN
    values = conv.diagnostics_values(msg)
    assert values == {'J': '0.0423123', 'n': '', 'variant': 'ES3'}


def test_planner_markers_of_paper_scene():
    from mpemda_ros import resources
    scene = scene_mod.load_scene(resources.default_scene_path())
    path = np.array([[0.0, 0, 0], [7, 0, 0], [20, 0, 0]])
    joints = np.array([[4.0, 0, 0], [6, 0, 0], [8, 0, 0]])
    msg = conv.planner_markers_msg(scene.obstacles, path, joints, 'world')
    assert msg.markers[0].action == Marker.DELETEALL
    namespaces = [m.ns for m in msg.markers[1:]]
    assert namespaces.count('obstacles') == len(scene.obstacles) == 5
    assert 'path' in namespaces and 'arm' in namespaces
    # The drawn primitives convert back to obstacles of the same shape.
    for marker, obstacle in zip(msg.markers[1:4], scene.obstacles[:3]):
        back, _ = conv.marker_to_obstacle(marker, 'world')
        probe = np.random.default_rng(2).normal(size=(50, 3)) * 3 + \
            obstacle.pose.matrix[:3, 3]
        assert np.allclose(back.distance(probe), obstacle.distance(probe), atol=1e-6)
