"""
Shared helpers of the node tests: a client node, message helpers, an in-process node.

The test modules import these (never each other): a client that records everything the
planner publishes and talks to it through topics, services and the parameter services; a
planner node and that client in a private context on a chosen ROS domain; waiting for a
status or a condition. ``bench/`` is put on the path for ``soak``.
"""

import contextlib
import os
import shutil
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from mpemda_ros import conversions as conv
from mpemda_ros import evaluation, node as node_mod, resources
from mpemda_ros import scene as scene_mod
from nav_msgs.msg import Path
from nav_msgs.srv import GetPlan
import numpy as np
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64MultiArray, Header
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

try:   # ros2 run's lookup; ros-jazzy-ament-index-python on PyPI, a test_depend of the package
    from ament_index_python.packages import get_package_prefix, PackageNotFoundError
except ImportError:
    get_package_prefix = PackageNotFoundError = None

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TIMEOUT = 10.0
NODE = node_mod.NODE_NAME


def package_prefix(environ=None):
    """
    Return the install prefix of mpemda_ros in the ament index, or None.

    The first prefix of AMENT_PREFIX_PATH that holds the package's marker
    ``share/ament_index/resource_index/packages/mpemda_ros`` (``colcon test`` sets the
    variable to the install space), as ``ament_index_python.get_package_prefix`` finds it;
    without that module the prefixes are searched here the same way.
    """
    environ = os.environ if environ is None else environ
    if get_package_prefix is not None and environ is os.environ:
        try:
            return get_package_prefix('mpemda_ros')
        except (PackageNotFoundError, LookupError, EnvironmentError):
            return None
    for prefix in environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        marker = os.path.join(prefix, 'share', 'ament_index', 'resource_index', 'packages',
                              'mpemda_ros')
        if prefix and os.path.isfile(marker):
            return prefix
    return None


def planner_executable(environ=None):
    """
    Return the ``planner`` executable that ``ros2 run mpemda_ros planner`` starts, or None.

    Every test that runs the node as a process starts it through this: the launcher in
    ``<prefix>/lib/mpemda_ros`` of the package's prefix in the ament index (as ``ros2 run``),
    else the console script beside this interpreter (the venv of scripts/bootstrap.sh), else
    ``planner`` on PATH.
    """
    environ = os.environ if environ is None else environ
    prefix = package_prefix(environ)
    candidates = [] if prefix is None else [os.path.join(prefix, 'lib', 'mpemda_ros', 'planner')]
    candidates.append(os.path.join(os.path.dirname(sys.executable), 'planner'))
    for candidate in candidates:
        if os.path.isfile(candidate) and os.access(candidate, os.X_OK):
            return candidate
    return shutil.which('planner', path=environ.get('PATH'))


#: Why a process test skips when :func:`planner_executable` finds nothing.
NO_EXECUTABLE = ('planner executable not found: not in lib/mpemda_ros of an AMENT_PREFIX_PATH '
                 'prefix, beside the interpreter or on PATH (run scripts/bootstrap.sh or source '
                 'the colcon install space)')


def extra_domain(k):
    """
    Return the k-th (1 or 2) extra ROS domain of this test session.

    Concurrent sessions on one machine are kept apart by their ROS_DOMAIN_ID (conftest.py
    sets one when it is unset); a module that runs node processes beside its in-process
    planner needs further domains, ``(3 d + k) mod 233`` for session domain d: distinct
    from the extra domains of any session whose domain differs from this one by less than
    78 (3 is invertible mod 233).
    """
    assert k in (1, 2)
    return (3 * int(os.environ['ROS_DOMAIN_ID']) + k) % 233


class Client:
    """A test client node: records everything the planner publishes."""

    def __init__(self, context, namespace=''):
        self.node = rclpy.create_node('mpemda_test_client', context=context,
                                      namespace=namespace)
        # The planner in the same namespace: its services and its diagnostics status name
        # (diagnostic_updater's: the fully qualified node name without the leading slash).
        self.planner = '%s/%s' % (namespace.rstrip('/'), NODE) if namespace else '/' + NODE
        self.status_prefix = self.planner.lstrip('/') + ':'
        self._cond = threading.Condition()
        self.received = {name: [] for name in ('path', 'trajectory', 'markers', 'setpoints',
                                               'cables', 'diagnostics')}
        n = self.node
        n.create_subscription(Path, 'planned_path', self._store('path'),
                              node_mod.LATCHED_QOS)
        n.create_subscription(JointTrajectory, 'joint_trajectory', self._store('trajectory'),
                              node_mod.LATCHED_QOS)
        n.create_subscription(MarkerArray, 'planner_markers', self._store('markers'),
                              node_mod.LATCHED_QOS)
        n.create_subscription(JointState, 'joint_setpoints', self._store('setpoints'), 10)
        n.create_subscription(Float64MultiArray, 'cable_commands', self._store('cables'), 10)
        n.create_subscription(DiagnosticArray, '/diagnostics', self._store('diagnostics'), 10)
        self.goal_pub = n.create_publisher(PoseStamped, 'goal_pose', node_mod.GOAL_QOS)
        self.obstacles_pub = n.create_publisher(MarkerArray, 'obstacles', node_mod.LATCHED_QOS)
        self.cloud_pub = n.create_publisher(PointCloud2, 'obstacle_cloud',
                                            qos_profile_sensor_data)
        self.set_client = n.create_client(SetParameters, '%s/set_parameters' % self.planner)
        self.get_client = n.create_client(GetParameters, '%s/get_parameters' % self.planner)
        self.replan_client = n.create_client(Trigger, '%s/replan' % self.planner)
        self.cancel_client = n.create_client(Trigger, '%s/cancel' % self.planner)
        self.plan_client = n.create_client(GetPlan, '%s/plan' % self.planner)

    def _store(self, name):
        def callback(msg):
            with self._cond:
                self.received[name].append((time.monotonic(), msg))
                self._cond.notify_all()
        return callback

    def count(self, name):
        """Return how many messages of ``name`` arrived so far."""
        with self._cond:
            return len(self.received[name])

    def latest(self, name):
        """Return the newest message of ``name`` or None."""
        with self._cond:
            return self.received[name][-1][1] if self.received[name] else None

    def wait(self, name, after=0, predicate=None, timeout=TIMEOUT):
        """Return the first message of ``name`` with index >= after matching ``predicate``."""
        deadline = time.monotonic() + timeout
        index = after
        with self._cond:
            while True:
                while index < len(self.received[name]):
                    msg = self.received[name][index][1]
                    index += 1
                    if predicate is None or predicate(msg):
                        return msg
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def wait_diagnostic(self, after, text, timeout=TIMEOUT):
        """Return the first planner status after ``after`` whose message contains ``text``."""
        msg = self.wait('diagnostics', after, lambda m: any(
            s.name.startswith(self.status_prefix) and text in s.message for s in m.status),
            timeout)
        return None if msg is None else msg.status[0]

    def wait_matched(self, timeout=TIMEOUT):
        """Wait until the planner's subscriptions and services are discovered."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.goal_pub.get_subscription_count() and \
                    self.obstacles_pub.get_subscription_count() and \
                    self.cloud_pub.get_subscription_count() and \
                    self.set_client.service_is_ready() and self.replan_client.service_is_ready():
                return True
            time.sleep(0.05)
        return False

    def call(self, client, request, timeout=TIMEOUT):
        """Call a service and wait for the response (the executor spins elsewhere)."""
        assert client.wait_for_service(timeout_sec=timeout)
        future = client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        assert done.wait(timeout), 'no service response'
        return future.result()

    def set_parameters(self, **values):
        """Set parameters through /mpemda_planner/set_parameters; return the results."""
        request = SetParameters.Request()
        for name, value in values.items():
            request.parameters.append(Parameter(name=name.replace('__', '.'),
                                                value=parameter_value(value)))
        return self.call(self.set_client, request).results

    def get_parameter(self, name):
        """Return the current value of one planner parameter."""
        response = self.call(self.get_client, GetParameters.Request(names=[name]))
        return from_parameter_value(response.values[0])

    def publish_goal(self, xyz, frame='world', quat=(0.0, 0.0, 0.0, 1.0)):
        """Publish a goal_pose as RViz's goal tool does."""
        msg = PoseStamped(header=Header(frame_id=frame))
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in xyz)
        (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
         msg.pose.orientation.w) = quat
        self.goal_pub.publish(msg)


def parameter_value(value):
    """Return the rcl_interfaces ParameterValue of a Python value."""
    if isinstance(value, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    if isinstance(value, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    if isinstance(value, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    if isinstance(value, str):
        return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
    return ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                          double_array_value=[float(v) for v in value])


def from_parameter_value(value):
    """Return the Python value of an rcl_interfaces ParameterValue."""
    return {ParameterType.PARAMETER_BOOL: lambda v: v.bool_value,
            ParameterType.PARAMETER_INTEGER: lambda v: v.integer_value,
            ParameterType.PARAMETER_DOUBLE: lambda v: v.double_value,
            ParameterType.PARAMETER_STRING: lambda v: v.string_value,
            ParameterType.PARAMETER_DOUBLE_ARRAY: lambda v: list(v.double_array_value),
            }[value.type](value)


def sphere_marker(mid, xyz, radius, ns='test', frame='world', kind=Marker.SPHERE):
    """Return an ADD marker of a sphere (scale = diameter)."""
    m = Marker(header=Header(frame_id=frame), ns=ns, id=mid, type=kind, action=Marker.ADD)
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in xyz)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 2.0 * radius
    return m


def path_of(msg):
    """Return the (K, 3) positions of a nav_msgs/Path."""
    return conv.path_from_msg(msg)


def point_at_x(path, x):
    """Return the point of a path (increasing in x there) at abscissa x."""
    k = int(np.searchsorted(path[:, 0], x))
    a, b = path[k - 1], path[k]
    return a + (b - a) * (x - a[0]) / (b[0] - a[0])


def paper_scene():
    """Return the installed paper scene."""
    return scene_mod.load_scene(resources.default_scene_path())


def check_plan(path, goal, scene, clearance=0.6):
    """Assert that a planned path starts at the origin, ends at the goal and keeps clearance."""
    assert np.allclose(path[0], [0, 0, 0], atol=1e-6)
    assert np.allclose(path[-1], goal, atol=1e-6)
    assert evaluation.path_min_distance(scene, path) >= clearance - 1e-6


@contextlib.contextmanager
def planner_in_process(domain_id=None, parameter_overrides=None, namespace='',
                       executor_class=SingleThreadedExecutor, args=None):
    """
    Yield (planner node, client) spinning in one executor thread of a private context.

    ``domain_id`` None uses the environment's ROS domain. The planner and the client are
    in ``namespace``; ``args`` are the context's command line (``['--ros-args', ...]``). The
    planner's startup plan has been received when this yields.
    """
    with ros_context(domain_id, args) as context:
        overrides = [rclpy.parameter.Parameter(name, value=value)
                     for name, value in (parameter_overrides or {}).items()]
        planner = node_mod.PlannerNode(context=context, parameter_overrides=overrides,
                                       namespace=namespace)
        client = Client(context, namespace)
        with spinning(context, [planner, client.node], executor_class):
            try:
                assert client.wait_matched(), 'planner not discovered'
                assert client.wait('path') is not None, 'no startup plan'
                yield planner, client
            finally:
                planner.stop()


@contextlib.contextmanager
def ros_context(domain_id=None, args=None):
    """Yield a private, initialized rclpy context; shut it down afterwards."""
    context = rclpy.Context()
    rclpy.init(context=context, args=args,
               domain_id=None if domain_id is None else int(domain_id))
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


@contextlib.contextmanager
def spinning(context, nodes, executor_class=SingleThreadedExecutor):
    """Spin ``nodes`` in one executor thread; stop any planner among them and destroy them."""
    executor = executor_class(context=context)
    for node in nodes:
        executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield executor
    finally:
        for node in nodes:
            if hasattr(node, 'stop'):
                node.stop()
        executor.shutdown(timeout_sec=1.0)
        # The spin thread may still be in a callback (rclpy 7.1's shutdown does not wait):
        # let it finish before the node's publishers are destroyed.
        thread.join(2.0)
        for node in nodes:
            node.destroy_node()


def wait_idle(planner, timeout=TIMEOUT):
    """Wait until the planner's worker has nothing left to do (test-side introspection)."""
    return wait_until(planner.store.idle, timeout)


def status_values(status):
    """Return the key -> value pairs of a DiagnosticStatus."""
    return {kv.key: kv.value for kv in status.values}


def wait_status(client, after, predicate, timeout=TIMEOUT):
    """Return the first planner DiagnosticStatus after index ``after`` matching ``predicate``."""
    msg = client.wait('diagnostics', after, lambda m: bool(m.status) and m.status[0].name
                      .startswith(client.status_prefix) and predicate(m.status[0]), timeout)
    return None if msg is None else msg.status[0]


def wait_until(predicate, timeout=TIMEOUT, period=0.02):
    """Wait until ``predicate()`` holds; return whether it did."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return predicate()
