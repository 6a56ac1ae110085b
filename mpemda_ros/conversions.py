"""
Conversions between ROS messages and the domain objects of mpemda_ros.

Pure functions, testable without DDS: besides :mod:`mpemda_ros.node` this is the only module
that imports ROS messages. Every function that reads a message validates it and raises
:class:`ConversionError` with a reason a user can act on (the node logs it and reports it
on ``/diagnostics``); nothing here logs or keeps state.

Conventions
-----------
* Quaternions are ``(x, y, z, w)`` as in geometry_msgs.
* RViz markers and our obstacles differ in two ways: marker scales are full extents
  (a SPHERE's ``scale.x`` is its diameter), and a CYLINDER marker is centred on its pose
  while our :class:`~mpemda_ros.scene.Cylinder` has its origin at the bottom face centre.
"""

import array
import math
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose as PoseMsg, PoseStamped, Quaternion
from mpemda_ros import scene as scene_mod
from nav_msgs.msg import Path
import numpy as np
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Float64MultiArray, Header, MultiArrayDimension, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from visualization_msgs.msg import Marker, MarkerArray

#: Obstacle key of a marker: (namespace, id), as RViz identifies markers.
MarkerKey = Tuple[str, int]

MARKER_TYPE_NAMES = {
    Marker.ARROW: 'ARROW', Marker.CUBE: 'CUBE', Marker.SPHERE: 'SPHERE',
    Marker.CYLINDER: 'CYLINDER', Marker.LINE_STRIP: 'LINE_STRIP', Marker.LINE_LIST: 'LINE_LIST',
    Marker.CUBE_LIST: 'CUBE_LIST', Marker.SPHERE_LIST: 'SPHERE_LIST', Marker.POINTS: 'POINTS',
    Marker.TEXT_VIEW_FACING: 'TEXT_VIEW_FACING', Marker.MESH_RESOURCE: 'MESH_RESOURCE',
    Marker.TRIANGLE_LIST: 'TRIANGLE_LIST', Marker.ARROW_STRIP: 'ARROW_STRIP'}

_FLOAT_TYPES = {PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8'}
_FIELD_SIZES = {PointField.INT8: 1, PointField.UINT8: 1, PointField.INT16: 2,
                PointField.UINT16: 2, PointField.INT32: 4, PointField.UINT32: 4,
                PointField.FLOAT32: 4, PointField.FLOAT64: 8}


class ConversionError(ValueError):
    """A message that cannot be turned into a domain object; the text says why."""


# --------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------

def _rotations_x_to(directions: np.ndarray) -> np.ndarray:
    """Return :func:`rotation_x_to` of every row of ``directions`` (M, 3) as (M, 3, 3)."""
    x = np.asarray(directions, dtype=float).reshape(-1, 3)
    norms = np.sqrt(np.einsum('ij,ij->i', x, x))
    degenerate = ~(np.isfinite(norms) & (norms >= 1e-12))
    with np.errstate(divide='ignore', invalid='ignore'):
        x = x / norms[:, None]
        helper = np.where((np.abs(x[:, 2]) < 0.9)[:, None], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
        y = np.cross(helper, x)
        y = y / np.sqrt(np.einsum('ij,ij->i', y, y))[:, None]
    z = np.cross(x, y)
    rotations = np.stack([x, y, z], axis=2)
    rotations[degenerate] = np.eye(3)
    return rotations


def _quaternion_of(m: List[List[float]]) -> Tuple[float, float, float, float]:
    """Return the unit quaternion of a rotation matrix given as nested lists (Shepperd)."""
    trace = m[0][0] + m[1][1] + m[2][2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s, 0.25 * s
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2])
        q = 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s, (m[2][1] - m[1][2]) / s
    elif m[1][1] > m[2][2]:
        s = 2.0 * math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2])
        q = (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s, (m[0][2] - m[2][0]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1])
        q = (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s, (m[1][0] - m[0][1]) / s
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm


def quaternion_to_matrix(quat_xyzw: Sequence[float]) -> np.ndarray:
    """
    Return the rotation matrix of a quaternion (normalised first).

    Parameters
    ----------
    quat_xyzw : sequence of 4 float
        The quaternion ``(x, y, z, w)``.

    Returns
    -------
    ndarray, shape (3, 3)

    Raises
    ------
    ConversionError
        If the quaternion is non-finite or (close to) zero.

    """
    q = np.asarray(quat_xyzw, dtype=float)
    norm = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else float('nan')
    if not math.isfinite(norm) or norm < 1e-9:
        raise ConversionError('invalid orientation quaternion %s' % (q.tolist(),))
    x, y, z, w = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quaternion(rotation: np.ndarray) -> Tuple[float, float, float, float]:
    """Return the unit quaternion ``(x, y, z, w)`` of a rotation matrix (Shepperd's method)."""
    return _quaternion_of(np.asarray(rotation, dtype=float).reshape(3, 3).tolist())


def rotation_x_to(direction: np.ndarray) -> np.ndarray:
    """
    Return a rotation matrix whose x axis points along ``direction`` (minimal twist).

    The helper axis is world z unless the direction is (nearly) vertical, then world y; a
    zero or non-finite direction gives the identity.
    """
    return _rotations_x_to(np.asarray(direction, dtype=float).reshape(1, 3))[0]


def pose_msg_to_arrays(pose: PoseMsg) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return ``(position (3,), quaternion_xyzw (4,))`` of a geometry_msgs/Pose.

    Raises
    ------
    ConversionError
        If a value is NaN or infinite or the quaternion is zero.

    """
    position = np.array([pose.position.x, pose.position.y, pose.position.z], dtype=float)
    quat = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z,
                     pose.orientation.w], dtype=float)
    if not np.all(np.isfinite(position)):
        raise ConversionError('non-finite position %s' % (position.tolist(),))
    quaternion_to_matrix(quat)  # raises for a non-finite or zero quaternion
    return position, quat


def pose_to_msg(matrix: np.ndarray) -> PoseMsg:
    """Return the geometry_msgs/Pose of a (4, 4) homogeneous transform."""
    matrix = np.asarray(matrix, dtype=float)
    x, y, z, w = matrix_to_quaternion(matrix[:3, :3])
    msg = PoseMsg()
    msg.position = Point(x=float(matrix[0, 3]), y=float(matrix[1, 3]), z=float(matrix[2, 3]))
    msg.orientation = Quaternion(x=x, y=y, z=z, w=w)
    return msg


def check_frame(frame_id: str, expected: str, what: str) -> None:
    """
    Raise :class:`ConversionError` naming both frames unless ``frame_id == expected``.

    tf2 is not available from the wheels, so nothing is transformed: a message in another
    frame is rejected.
    """
    if frame_id != expected:
        raise ConversionError('%s is in frame %r but the planning frame is %r (no tf2: '
                              'publish in %r)' % (what, frame_id, expected, expected))


# --------------------------------------------------------------------------------------
# Subscriptions: goal, markers, cloud
# --------------------------------------------------------------------------------------

def goal_from_pose_stamped(msg: PoseStamped, frame_id: str, use_orientation: bool,
                           what: str = 'goal_pose') -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """
    Return the goal position and, when wanted, the approach direction of a goal pose.

    Parameters
    ----------
    msg : geometry_msgs/PoseStamped
        As RViz's goal tool publishes it.
    frame_id : str
        The planning frame; another frame is rejected.
    use_orientation : bool
        Return the pose's x axis as the approach direction (else None).
    what : str
        The input's name in the error messages.

    Returns
    -------
    goal : ndarray, shape (3,)
    direction : ndarray, shape (3,) or None

    Raises
    ------
    ConversionError
        Wrong frame, non-finite values, or a zero quaternion when the orientation is used.

    """
    check_frame(msg.header.frame_id, frame_id, what)
    p = msg.pose.position
    goal = np.array([p.x, p.y, p.z], dtype=float)
    if not np.all(np.isfinite(goal)):
        raise ConversionError('%s has a non-finite position %s' % (what, goal.tolist()))
    if not use_orientation:
        return goal, None
    o = msg.pose.orientation
    try:
        rotation = quaternion_to_matrix([o.x, o.y, o.z, o.w])
    except ConversionError as error:
        raise ConversionError('%s: %s' % (what, error)) from None
    return goal, rotation[:, 0].copy()


#: How far the start of a ``~/plan`` request may be from the ``start`` parameter (m).
PLAN_START_TOLERANCE = 1e-3


def get_plan_request(request: object, frame_id: str, start: Sequence[float],
                     use_orientation: bool) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """
    Return the goal and approach direction of a nav_msgs/GetPlan request (``~/plan``).

    The node plans from its ``start`` parameter only (the entry point of the arm): the
    request's start is that start when its frame_id is empty, else it must be in the
    planning frame and within :data:`PLAN_START_TOLERANCE` of it. The goal is converted as
    a goal_pose (:func:`goal_from_pose_stamped`); ``tolerance`` is not used (the goal is
    planned exactly).

    Raises
    ------
    ConversionError
        A start elsewhere or in another frame, or a goal that goal_pose would reject.

    """
    given = request.start
    if given.header.frame_id:
        check_frame(given.header.frame_id, frame_id, 'start')
        p = given.pose.position
        position = np.array([p.x, p.y, p.z], dtype=float)
        configured = np.asarray(start, dtype=float)
        offset = float(np.linalg.norm(position - configured))
        if not offset <= PLAN_START_TOLERANCE:
            raise ConversionError(
                'start %s is %.4g m from the configured start %s (more than %g m): the '
                'planner plans from its start parameter only' % (
                    np.round(position, 4).tolist(), offset, configured.tolist(),
                    PLAN_START_TOLERANCE))
    return goal_from_pose_stamped(request.goal, frame_id, use_orientation, what='goal')


def marker_to_obstacle(marker: Marker, frame_id: str) -> Tuple[object, List[str]]:
    """
    Return the obstacle a CUBE, SPHERE, CYLINDER or TRIANGLE_LIST marker describes.

    Parameters
    ----------
    marker : visualization_msgs/Marker
        An ADD/MODIFY marker. Scales are full extents as RViz draws them.
    frame_id : str
        The planning frame.

    Returns
    -------
    obstacle : scene obstacle
        ``Cuboid`` (size = scale), ``Sphere`` (radius = scale/2), ``Cylinder`` (radius =
        scale.x/2, height = scale.z, origin moved from the centre to the bottom face) or
        ``TriangleMesh`` (the points, scaled, as a closed mesh). Named ``ns/id``.
    warnings : list of str
        Conservative approximations made: a non-uniform SPHERE becomes its bounding sphere
        (radius = max scale / 2), an elliptic CYLINDER the bounding circular one.

    Raises
    ------
    ConversionError
        Wrong frame, unsupported type (named), non-finite or non-positive sizes, a
        TRIANGLE_LIST whose point count is not a positive multiple of 3.

    """
    name = '%s/%d' % (marker.ns, marker.id)
    kind = MARKER_TYPE_NAMES.get(marker.type, 'type %d' % marker.type)
    what = 'marker %s (%s)' % (name, kind)
    check_frame(marker.header.frame_id, frame_id, what)
    if marker.type not in (Marker.CUBE, Marker.SPHERE, Marker.CYLINDER, Marker.TRIANGLE_LIST):
        raise ConversionError('%s: unsupported marker type %s (supported: CUBE, SPHERE, '
                              'CYLINDER, TRIANGLE_LIST)' % (what, kind))
    try:
        position, quat = pose_msg_to_arrays(marker.pose)
    except ConversionError as error:
        raise ConversionError('%s: %s' % (what, error)) from None
    scale = np.array([marker.scale.x, marker.scale.y, marker.scale.z], dtype=float)
    if not np.all(np.isfinite(scale)) or np.any(scale <= 0.0):
        raise ConversionError('%s: scale must be finite and positive, got %s'
                              % (what, scale.tolist()))
    warnings: List[str] = []
    try:
        return _marker_solid(marker, name, what, scale, position, quat, warnings), warnings
    except ConversionError:
        raise
    except ValueError as error:
        # A solid the scene rejects although the scale passed (half a subnormal scale is
        # 0, a degenerate mesh): the scene's reason, named by the marker.
        raise ConversionError('%s: %s' % (what, error)) from None


def _marker_solid(marker: Marker, name: str, what: str, scale: np.ndarray,
                  position: np.ndarray, quat: np.ndarray, warnings: List[str]):
    """
    Return the obstacle of a checked marker (:func:`marker_to_obstacle`).

    Notes go to ``warnings``; the scene's constructors raise ValueError for a degenerate
    solid.
    """
    pose = scene_mod.Pose.from_xyz_quat(position, quat)
    if marker.type == Marker.CUBE:
        return scene_mod.Cuboid(size=tuple(float(v) for v in scale), pose=pose, name=name)
    if marker.type == Marker.SPHERE:
        if np.ptp(scale) > 1e-9 * max(1.0, scale.max()):
            warnings.append('%s: non-uniform scale %s, using the bounding sphere of radius %g'
                            % (what, scale.tolist(), scale.max() / 2.0))
        return scene_mod.Sphere(radius=float(scale.max() / 2.0), pose=pose, name=name)
    if marker.type == Marker.CYLINDER:
        if abs(scale[0] - scale[1]) > 1e-9 * max(1.0, scale[0]):
            warnings.append('%s: elliptic cylinder %s, using the bounding circular one of '
                            'radius %g' % (what, scale.tolist(), max(scale[0], scale[1]) / 2))
        height = float(scale[2])
        rotation = pose.matrix[:3, :3]
        # RViz centres the cylinder on its pose; ours starts at the bottom face.
        bottom = position - rotation[:, 2] * height / 2.0
        return scene_mod.Cylinder(radius=float(max(scale[0], scale[1]) / 2.0), height=height,
                                  pose=scene_mod.Pose.from_xyz_quat(bottom, quat),
                                  name=name)
    points = np.array([[p.x, p.y, p.z] for p in marker.points], dtype=float).reshape(-1, 3)
    if len(points) == 0 or len(points) % 3:
        raise ConversionError('%s: needs a positive multiple of 3 points, got %d'
                              % (what, len(points)))
    if not np.all(np.isfinite(points)):
        raise ConversionError('%s: non-finite vertex' % what)
    points = points * scale  # RViz scales TRIANGLE_LIST vertices by marker.scale
    # Shared corners become one vertex, so that the mesh is closed for the inside test.
    vertices, inverse = np.unique(np.round(points, 9), axis=0, return_inverse=True)
    faces = np.asarray(inverse, dtype=int).reshape(-1, 3)
    return scene_mod.TriangleMesh(vertices=vertices, faces=faces, pose=pose, name=name)


def apply_marker_array(current: Dict[MarkerKey, object], msg: MarkerArray, frame_id: str
                       ) -> Tuple[Dict[MarkerKey, object], List[str]]:
    """
    Apply a MarkerArray to the obstacles kept by (ns, id), as RViz applies markers.

    ADD/MODIFY replace the obstacle of the same (ns, id), DELETE removes it, DELETEALL clears
    everything added before it (in the message order). A marker that cannot be converted is
    skipped with a warning; the others are applied.

    Parameters
    ----------
    current : dict
        (ns, id) -> obstacle before the message; not modified.
    msg : visualization_msgs/MarkerArray
        The markers, applied in their order.
    frame_id : str
        The planning frame.

    Returns
    -------
    obstacles : dict
        (ns, id) -> obstacle after the message.
    warnings : list of str
        One per skipped marker or approximation.

    """
    result = dict(current)
    warnings: List[str] = []
    for marker in msg.markers:
        key = (marker.ns, int(marker.id))
        if marker.action == Marker.DELETEALL:
            result.clear()
        elif marker.action == Marker.DELETE:
            result.pop(key, None)
        elif marker.action == Marker.ADD:  # MODIFY has the same value
            try:
                obstacle, notes = marker_to_obstacle(marker, frame_id)
            except ConversionError as error:
                warnings.append(str(error))
                continue
            warnings.extend(notes)
            result[key] = obstacle
        else:
            warnings.append('marker %s/%d: unknown action %d' % (marker.ns, marker.id,
                                                                 marker.action))
    return result, warnings


def pointcloud2_to_xyz(msg: PointCloud2, frame_id: str) -> Tuple[np.ndarray, int]:
    """
    Return the finite x, y, z points of a PointCloud2 and the number of dropped ones.

    The fields x, y, z may be FLOAT32 or FLOAT64 at any offsets, with any ``point_step`` and
    ``row_step`` padding and either byte order; the data are read through strided numpy
    views of the buffer (no per-point Python loop; the usual x, y, z-adjacent layout is
    converted by one copy). Points with a NaN or infinite coordinate (sensors mark missing
    returns so) are dropped.

    Parameters
    ----------
    msg : sensor_msgs/PointCloud2
        The cloud; its header's frame must be ``frame_id``.
    frame_id : str
        The planning frame.

    Returns
    -------
    points : ndarray, shape (P, 3) float64
        May be empty when every point was dropped or the cloud is empty.
    dropped : int
        Points dropped as non-finite.

    Raises
    ------
    ConversionError
        Wrong frame, missing or non-float x/y/z fields, fields beyond ``point_step``,
        ``row_step`` or ``data`` too short for ``width * height`` points.

    """
    check_frame(msg.header.frame_id, frame_id, 'obstacle_cloud')
    fields = {f.name: f for f in msg.fields}
    missing = [axis for axis in 'xyz' if axis not in fields]
    if missing:
        raise ConversionError('obstacle_cloud lacks field(s) %s (has: %s)'
                              % (', '.join(missing), ', '.join(sorted(fields)) or 'none'))
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    count = width * height
    if count == 0:
        return np.zeros((0, 3)), 0
    endian = '>' if msg.is_bigendian else '<'
    formats, offsets = [], []
    for axis in 'xyz':
        field = fields[axis]
        if field.datatype not in _FLOAT_TYPES:
            raise ConversionError('obstacle_cloud field %s has datatype %d; expected FLOAT32 '
                                  '(7) or FLOAT64 (8)' % (axis, field.datatype))
        size = _FIELD_SIZES[field.datatype]
        if field.offset + size > point_step:
            raise ConversionError('obstacle_cloud field %s (offset %d, %d bytes) lies beyond '
                                  'point_step %d' % (axis, field.offset, size, point_step))
        formats.append(endian + _FLOAT_TYPES[field.datatype])
        offsets.append(int(field.offset))
    if row_step < width * point_step:
        raise ConversionError('obstacle_cloud row_step %d < width %d * point_step %d'
                              % (row_step, width, point_step))
    data = memoryview(msg.data).cast('B') if not isinstance(msg.data, bytes) else msg.data
    needed = row_step * (height - 1) + width * point_step
    if len(data) < needed:
        raise ConversionError('obstacle_cloud data has %d bytes, %d points need %d'
                              % (len(data), count, needed))
    raw = np.frombuffer(data, dtype=np.uint8, count=needed)
    if row_step != width * point_step:
        # Padded rows: cut each row to its points, then read them as one block.
        rows = np.lib.stride_tricks.as_strided(raw, shape=(height, width * point_step),
                                               strides=(row_step, 1))
        raw = np.ascontiguousarray(rows).reshape(-1)
    points = _xyz_block(raw[:count * point_step], count, point_step, formats, offsets)
    # One pass over the flat array; the row mask and the copy only when a value is bad.
    if np.isfinite(points).all():
        return points, 0
    finite = np.isfinite(points).all(axis=1)
    return points[finite], int(count - finite.sum())


def _xyz_block(raw: np.ndarray, count: int, point_step: int, formats: List[str],
               offsets: List[int]) -> np.ndarray:
    """
    Return the x, y, z fields of ``count`` packed records as a new (count, 3) float64 array.

    Parameters
    ----------
    raw : ndarray, shape (count * point_step,) uint8
        The records, ``point_step`` bytes each.
    count, point_step : int
        Number of records and bytes per record.
    formats : list of 3 str
        numpy formats (byte order and type) of x, y, z.
    offsets : list of 3 int
        Byte offsets of x, y, z in a record.

    Returns
    -------
    ndarray, shape (count, 3) float64, C-contiguous
        Exactly the stored values (float32 widened without rounding).

    """
    size = np.dtype(formats[0]).itemsize
    if (formats[0] == formats[1] == formats[2] and offsets[1] == offsets[0] + size
            and offsets[2] == offsets[0] + 2 * size):
        # x, y, z adjacent and of one type (the usual layout): a strided (count, 3) view of
        # the buffer, converted by one copy.
        view = np.ndarray((count, 3), dtype=formats[0], buffer=raw, offset=offsets[0],
                          strides=(point_step, size))
        return view.astype(np.float64)
    out = np.empty((count, 3))
    for k in range(3):
        out[:, k] = np.ndarray((count,), dtype=formats[k], buffer=raw, offset=offsets[k],
                               strides=(point_step,))
    return out


def xyz_to_pointcloud2(points: np.ndarray, frame_id: str, stamp: Optional[Time] = None,
                       dtype: str = 'f4', point_step: Optional[int] = None,
                       big_endian: bool = False) -> PointCloud2:
    """
    Return an unorganised PointCloud2 (height 1) holding ``points`` as fields x, y, z.

    Parameters
    ----------
    points : array_like, shape (P, 3)
        The points, in the order of the cloud.
    frame_id : str
        Frame of the header.
    stamp : builtin_interfaces/Time, optional
        Stamp of the header (default: zero).
    dtype : str
        ``'f4'`` (FLOAT32) or ``'f8'`` (FLOAT64).
    point_step : int, optional
        Bytes per point (padding after z when larger than 3 * size).
    big_endian : bool
        Byte order of the data.

    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    size = 4 if dtype == 'f4' else 8
    step = point_step or 3 * size
    endian = '>' if big_endian else '<'
    record = np.dtype({'names': ['x', 'y', 'z'], 'formats': [endian + dtype] * 3,
                       'offsets': [0, size, 2 * size], 'itemsize': step})
    array = np.zeros(len(points), dtype=record)
    for i, axis in enumerate('xyz'):
        array[axis] = points[:, i]
    msg = PointCloud2()
    msg.header = Header(frame_id=frame_id, stamp=stamp or Time())
    msg.height, msg.width = 1, len(points)
    datatype = PointField.FLOAT32 if dtype == 'f4' else PointField.FLOAT64
    msg.fields = [PointField(name=axis, offset=i * size, datatype=datatype, count=1)
                  for i, axis in enumerate('xyz')]
    msg.is_bigendian = big_endian
    msg.point_step, msg.row_step = step, step * len(points)
    msg.data = array.tobytes()
    msg.is_dense = True
    return msg


# --------------------------------------------------------------------------------------
# Publications: path, trajectory, setpoints, cables, diagnostics, markers
# --------------------------------------------------------------------------------------

def path_to_msg(path: np.ndarray, frame_id: str, stamp: Optional[Time] = None) -> Path:
    """
    Return the nav_msgs/Path of a polyline; each pose's x axis points along the path.

    The orientations are computed for all poses at once (the x axis along the segment to
    the next point, the last pose as the one before it; a zero segment gives identity).
    """
    path = np.asarray(path, dtype=float).reshape(-1, 3)
    header = Header(frame_id=frame_id, stamp=stamp or Time())
    msg = Path(header=header)
    if len(path) == 0:
        return msg
    rows = path.tolist()
    if len(rows) <= _PYTHON_POSES:
        # A short path (the usual planned path has 10-30 points): plain Python floats are
        # faster than numpy's per-call overhead, which a cold cache makes 5x larger.
        tangents = [[b[0] - a[0], b[1] - a[1], b[2] - a[2]] for a, b in zip(rows, rows[1:])]
        tangents = tangents + tangents[-1:] if tangents else [[1.0, 0.0, 0.0]]
        quats = [_quaternion_of(_rotation_x_to_rows(t)) for t in tangents]
    else:
        tangents = np.diff(path, axis=0)
        tangents = np.vstack([tangents, tangents[-1:]]) if len(tangents) else \
            np.array([[1.0, 0, 0]])
        quats = [_quaternion_of(m) for m in _rotations_x_to(tangents).tolist()]
    if _FAST_POSES:
        # Slot by slot (see _FAST_POINTS): Python floats from tolist() and _quaternion_of.
        msg.poses = [_filled(PoseStamped, header=header, pose=_filled(
            PoseMsg, position=_filled(Point, x=x, y=y, z=z),
            orientation=_filled(Quaternion, x=q[0], y=q[1], z=q[2], w=q[3])))
            for (x, y, z), q in zip(path.tolist(), quats)]
    else:
        msg.poses = [PoseStamped(header=header, pose=PoseMsg(
            position=Point(x=x, y=y, z=z),
            orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))
            for (x, y, z), q in zip(path.tolist(), quats)]
    return msg


#: Paths of at most this many points get their orientations in plain Python floats.
_PYTHON_POSES = 64


def _rotation_x_to_rows(direction: List[float]) -> List[List[float]]:
    """Return :func:`rotation_x_to` of one direction as nested lists, in plain Python."""
    dx, dy, dz = direction
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not (math.isfinite(norm) and norm >= 1e-12):
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    x = (dx / norm, dy / norm, dz / norm)
    # helper x x, helper = world z unless x is (nearly) vertical, then world y.
    y = (-x[1], x[0], 0.0) if abs(x[2]) < 0.9 else (x[2], 0.0, -x[0])
    scale = math.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
    y = (y[0] / scale, y[1] / scale, y[2] / scale)
    z = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
    return [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]


def path_from_msg(msg: Path) -> np.ndarray:
    """Return the positions of a nav_msgs/Path, shape (K, 3)."""
    return np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                     for p in msg.poses], dtype=float).reshape(-1, 3)


def duration_from_seconds(seconds: float) -> Duration:
    """Return a builtin_interfaces/Duration of a non-negative number of seconds."""
    nanoseconds = int(round(max(0.0, float(seconds)) * 1e9))
    return Duration(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def joint_trajectory_msg(joint_names: Sequence[str], positions: np.ndarray,
                         times: np.ndarray, frame_id: str,
                         stamp: Optional[Time] = None) -> JointTrajectory:
    """
    Return a trajectory_msgs/JointTrajectory with positions and velocities.

    Parameters
    ----------
    joint_names : sequence of str
        ``base_feed, link1_yaw, link1_pitch, ...`` (1 + 2N names).
    positions : ndarray, shape (F, 1 + 2N)
        Every point's joint positions in the order of ``joint_names``: metres, radians.
    times : ndarray, shape (F,)
        Time from start of each point, seconds (non-decreasing).
    frame_id : str
        Frame of the header.
    stamp : builtin_interfaces/Time, optional
        Zero (the default) means "start now" for trajectory controllers.

    """
    positions = np.asarray(positions, dtype=float)
    times = np.asarray(times, dtype=float)
    msg = JointTrajectory(header=Header(frame_id=frame_id, stamp=stamp or Time()),
                          joint_names=list(joint_names))
    if len(times) > 1:
        # Finite differences; 0 where two points share a time.
        dt = np.gradient(times)
        velocities = np.gradient(positions, axis=0) / np.where(dt > 0, dt, np.inf)[:, None]
    else:
        velocities = np.zeros_like(positions)
    # Built in one pass from prebuilt values: each point's positions and velocities are
    # byte slices of one C-contiguous float64 buffer (the message turns them into its
    # array('d') fields without a per-value check), the durations are rounded at once
    # (np.rint rounds half to even as round() does: the values of
    # duration_from_seconds).
    width = positions.shape[1] * 8 if positions.ndim == 2 else 0
    position_bytes = np.ascontiguousarray(positions, dtype=np.float64).tobytes()
    velocity_bytes = np.ascontiguousarray(velocities, dtype=np.float64).tobytes()
    clipped = np.fmax(times, 0.0)  # NaN -> 0 as max(0.0, nan) in duration_from_seconds
    if not np.all(np.isfinite(clipped)):
        raise OverflowError('cannot convert an infinite time_from_start to a Duration')
    nanoseconds = np.rint(clipped * 1e9).astype(np.int64)
    seconds = (nanoseconds // 1_000_000_000).tolist()
    remainders = (nanoseconds % 1_000_000_000).tolist()
    if _FAST_POINTS:
        msg.points = [_trajectory_point(position_bytes[i * width:(i + 1) * width],
                                        velocity_bytes[i * width:(i + 1) * width], sec, nanosec)
                      for i, (sec, nanosec) in enumerate(zip(seconds, remainders))]
    else:
        msg.points = [JointTrajectoryPoint(
            positions=position_bytes[i * width:(i + 1) * width],
            velocities=velocity_bytes[i * width:(i + 1) * width],
            time_from_start=Duration(sec=sec, nanosec=nanosec))
            for i, (sec, nanosec) in enumerate(zip(seconds, remainders))]
    return msg


def _slotted(*classes: type) -> bool:
    """Return whether every generated message class keeps each field ``f`` in slot ``_f``."""
    return all({'_check_fields'} | {'_' + name for name in cls.get_fields_and_field_types()}
               <= set(getattr(cls, '__slots__', ())) for cls in classes)


#: The generated message classes keep every field ``f`` in the slot ``_f`` (rosidl's Python
#: generator); then trajectory points and path poses are filled slot by slot (6 us -> 1 us
#: a point: the constructor's keyword handling, field checks, per-call imports and default
#: sub-messages are skipped; the values are float64 bytes, Python floats and ints made
#: here). test_conversions checks that the messages equal the constructor's, field by field
#: and serialized.
_FAST_POINTS = _slotted(JointTrajectoryPoint, Duration)
_FAST_POSES = _slotted(PoseStamped, PoseMsg, Point, Quaternion)


def _filled(cls: type, **fields: object) -> object:
    """Return a message of ``cls`` with every field given (already of the field's type)."""
    msg = cls.__new__(cls)
    msg._check_fields = False
    for name, value in fields.items():
        setattr(msg, '_' + name, value)
    return msg


def _trajectory_point(positions: bytes, velocities: bytes, sec: int,
                      nanosec: int) -> JointTrajectoryPoint:
    """Return a JointTrajectoryPoint of float64 bytes and a checked (sec, nanosec)."""
    duration = Duration.__new__(Duration)
    duration._check_fields = False
    duration._sec = sec
    duration._nanosec = nanosec
    point = JointTrajectoryPoint.__new__(JointTrajectoryPoint)
    point._check_fields = False
    point._positions = array.array('d', positions)
    point._velocities = array.array('d', velocities)
    point._accelerations = array.array('d')
    point._effort = array.array('d')
    point._time_from_start = duration
    return point


def joint_state_msg(joint_names: Sequence[str], positions: Sequence[float],
                    stamp: Optional[Time] = None,
                    velocities: Optional[Sequence[float]] = None) -> JointState:
    """Return a sensor_msgs/JointState setpoint."""
    msg = JointState(header=Header(stamp=stamp or Time()), name=list(joint_names),
                     position=[float(v) for v in positions])
    if velocities is not None:
        msg.velocity = [float(v) for v in velocities]
    return msg


def joint_state_position(msg: JointState, name: str) -> float:
    """Return the position of joint ``name`` in a JointState (ConversionError if none)."""
    names = list(msg.name)
    if name not in names:
        raise ConversionError('no joint %r in the JointState (joints %s)' % (name, names))
    index = names.index(name)
    if index >= len(msg.position) or not math.isfinite(float(msg.position[index])):
        raise ConversionError('joint %r has no finite position' % name)
    return float(msg.position[index])


def robot_description_msg(urdf_text: str) -> String:
    """Return the URDF text as the std_msgs/String of ``robot_description``."""
    return String(data=str(urdf_text))


def cable_commands_msg(displacements: np.ndarray) -> Float64MultiArray:
    """
    Return the slider displacements of one setpoint as a Float64MultiArray.

    Parameters
    ----------
    displacements : ndarray, shape (N, C)
        One row per link, one column per cable of that link (metres, positive = pulled in).

    Returns
    -------
    std_msgs/Float64MultiArray
        Row-major data of N * C values, layout dims ``link`` (size N, stride N*C) and
        ``cable`` (size C, stride C).

    """
    disp = np.asarray(displacements, dtype=float)
    links, cables = disp.shape
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label='link', size=links, stride=links * cables),
        MultiArrayDimension(label='cable', size=cables, stride=cables)]
    msg.layout.data_offset = 0
    msg.data = disp.reshape(-1).tolist()
    return msg


def _fmt(value: object) -> str:
    if value is None:
        return ''
    if isinstance(value, float):
        return '%.6g' % value
    return str(value)


def diagnostics_msg(level: str, message: str, values: Dict[str, object],
                    stamp: Optional[Time] = None, name: str = 'mpemda_planner: plan',
                    hardware_id: str = 'mpemda_planner') -> DiagnosticArray:
    """
    Return a DiagnosticArray with one status.

    Parameters
    ----------
    level : str
        ``'OK'``, ``'WARN'``, ``'ERROR'`` or ``'STALE'``.
    message : str
        The summary (status and reason).
    values : dict
        Key -> value; floats are printed with 6 significant digits.
    stamp : builtin_interfaces/Time, optional
        Stamp of the header (default: zero).
    name : str
        Name of the status.
    hardware_id : str
        Hardware id of the status.

    """
    levels = {'OK': DiagnosticStatus.OK, 'WARN': DiagnosticStatus.WARN,
              'ERROR': DiagnosticStatus.ERROR, 'STALE': DiagnosticStatus.STALE}
    status = DiagnosticStatus(level=levels[level], name=name, message=message,
                              hardware_id=hardware_id,
                              values=[KeyValue(key=k, value=_fmt(v)) for k, v in values.items()])
    return DiagnosticArray(header=Header(stamp=stamp or Time()), status=[status])


def diagnostics_values(msg: DiagnosticArray) -> Dict[str, str]:
    """Return the key -> value pairs of the first status of a DiagnosticArray."""
    if not msg.status:
        return {}
    return {kv.key: kv.value for kv in msg.status[0].values}


# Marker output for RViz ---------------------------------------------------------------

def _color(r: float, g: float, b: float, a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


def _points(points: np.ndarray) -> List[Point]:
    """Return geometry_msgs/Points of an array of shape (K, 3) (Python floats via tolist)."""
    return [Point(x=x, y=y, z=z)
            for x, y, z in np.asarray(points, dtype=float).reshape(-1, 3).tolist()]


def _line_strip(header: Header, ns: str, points: np.ndarray, width: float,
                color: ColorRGBA) -> Marker:
    """Return a LINE_STRIP marker (id 0 of ``ns``) through points of shape (K, 3)."""
    line = Marker(header=header, ns=ns, id=0, type=Marker.LINE_STRIP, action=Marker.ADD)
    line.pose.orientation.w = 1.0
    line.scale.x = float(width)
    line.color = color
    line.points = _points(points)
    return line


def _triangles_of_solid(kind: str, radius: float, height: float, segments: int = 24
                        ) -> np.ndarray:
    """Return (T*3, 3) triangle corners of a cone (apex at 0) or cylinder (bottom at 0)."""
    angles = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    ring = np.column_stack([radius * np.cos(angles), radius * np.sin(angles)])
    triangles = []
    for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:]):
        top0, top1 = (x0, y0, height), (x1, y1, height)
        if kind == 'cone':
            triangles += [(0.0, 0.0, 0.0), top0, top1, (0.0, 0.0, height), top1, top0]
        else:
            bottom0, bottom1 = (x0, y0, 0.0), (x1, y1, 0.0)
            triangles += [bottom0, bottom1, top1, bottom0, top1, top0,
                          (0.0, 0.0, 0.0), bottom1, bottom0, (0.0, 0.0, height), top0, top1]
    return np.asarray(triangles, dtype=float)


def obstacle_to_marker(obstacle: object, marker_id: int, frame_id: str,
                       stamp: Optional[Time] = None) -> Optional[Marker]:
    """
    Return an RViz marker drawing a scene obstacle (None for kinds not drawable).

    Spheres, cuboids and cylinders become the matching primitives; cones and incomplete
    cylinders triangle lists (the incomplete cylinder drawn whole, a conservative look);
    meshes their triangles; point clouds POINTS.
    """
    marker = Marker(header=Header(frame_id=frame_id, stamp=stamp or Time()), ns='obstacles',
                    id=int(marker_id), action=Marker.ADD)
    marker.color = _color(0.8, 0.3, 0.2, 0.6)
    name = type(obstacle).__name__
    matrix = np.asarray(obstacle.pose.matrix, dtype=float) if hasattr(obstacle, 'pose') \
        else np.eye(4)
    marker.pose = pose_to_msg(matrix)
    if name == 'Sphere':
        marker.type = Marker.SPHERE
        d = 2.0 * float(obstacle.radius)
        marker.scale.x = marker.scale.y = marker.scale.z = d
    elif name == 'Cuboid':
        marker.type = Marker.CUBE
        marker.scale.x, marker.scale.y, marker.scale.z = (float(v) for v in obstacle.size)
    elif name == 'Cylinder':
        marker.type = Marker.CYLINDER
        h = float(obstacle.height)
        centre = matrix.copy()
        centre[:3, 3] = matrix[:3, 3] + matrix[:3, 2] * h / 2.0  # RViz: centred
        marker.pose = pose_to_msg(centre)
        marker.scale.x = marker.scale.y = 2.0 * float(obstacle.radius)
        marker.scale.z = h
    elif name in ('Cone', 'IncompleteCylinder'):
        marker.type = Marker.TRIANGLE_LIST
        kind = 'cone' if name == 'Cone' else 'cylinder'
        corners = _triangles_of_solid(kind, float(obstacle.radius), float(obstacle.height))
        marker.points = _points(corners)
        marker.scale.x = marker.scale.y = marker.scale.z = 1.0
    elif name == 'TriangleMesh':
        marker.type = Marker.TRIANGLE_LIST
        corners = np.asarray(obstacle.vertices, float)[np.asarray(obstacle.faces).reshape(-1)]
        marker.points = _points(corners)
        marker.scale.x = marker.scale.y = marker.scale.z = 1.0
    elif name == 'PointCloud':
        marker.type = Marker.POINTS
        marker.pose = pose_to_msg(np.eye(4))
        points = np.asarray(obstacle.points, float)[:20000]  # keep RViz responsive
        marker.points = _points(points)
        marker.scale.x = marker.scale.y = 0.05
    else:
        return None
    return marker


def planner_markers_msg(obstacles: Iterable[object], path: np.ndarray,
                        joints: Optional[np.ndarray], frame_id: str,
                        stamp: Optional[Time] = None) -> MarkerArray:
    """
    Return the RViz markers of a plan: obstacles, the path and the arm's final pose.

    Parameters
    ----------
    obstacles : iterable of scene obstacles
        One marker each (:func:`obstacle_to_marker`; kinds it cannot draw are left out).
    path : ndarray, shape (K, 3)
        The planned path, drawn as a line strip.
    joints : ndarray, shape (N+1, 3), optional
        The arm's joint positions to draw (e.g. at the end of the motion).
    frame_id : str
        Frame of the markers.
    stamp : builtin_interfaces/Time, optional
        Stamp of the markers (default: zero).

    """
    header = Header(frame_id=frame_id, stamp=stamp or Time())
    markers = [Marker(header=header, action=Marker.DELETEALL)]  # drop markers of old plans
    for i, obstacle in enumerate(obstacles):
        marker = obstacle_to_marker(obstacle, i, frame_id, stamp)
        if marker is not None:
            markers.append(marker)
    markers.append(_line_strip(header, 'path', path, 0.05, _color(0.1, 0.7, 0.2)))
    if joints is not None and len(joints):
        joints = np.asarray(joints, dtype=float).reshape(-1, 3)
        arm = _line_strip(header, 'arm', joints, 0.12, _color(0.2, 0.4, 0.9))
        balls = Marker(header=header, ns='arm', id=1, type=Marker.SPHERE_LIST,
                       action=Marker.ADD)
        balls.pose.orientation.w = 1.0
        balls.scale.x = balls.scale.y = balls.scale.z = 0.25
        balls.color = _color(0.1, 0.1, 0.5)
        balls.points = list(arm.points)
        markers += [arm, balls]
    return MarkerArray(markers=markers)
