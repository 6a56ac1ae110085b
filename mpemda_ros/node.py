"""The ROS 2 node ``mpemda_planner``: the MPE-MDA planner as a component of a robot stack.

Run it with ``ros2 run mpemda_ros planner`` (or the console script ``planner``). The ROS
interface (topics, QoS, services, parameters) is the contract of shared/design.md and is
tabled in docs/interface.md.

Threading
---------
Subscription, service and parameter callbacks run in the executor thread and only store
the newest inputs under ``self._lock`` and wake the worker (a ``threading.Condition``); they
never plan. One worker thread plans with the newest inputs; the planner's cancel callback
returns True as soon as newer inputs arrived, ``~/cancel`` was called or the node stops,
so a new goal or obstacle set preempts a running plan at once. A result made stale by
newer inputs is dropped; only a SUCCEEDED plan replaces the published one, so bad inputs
never lose the last good plan. Setpoints are streamed by an executor timer from arrays the
worker prepared.
"""

import dataclasses
import gc
import math
import os
import signal
import sys
import threading
import time
from typing import Dict, List, Optional, Set, Tuple

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64MultiArray, Header
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from mpemda_ros import (cables, conversions, evaluation, follow, invariants, pipeline,
                        resources, sweep)
from mpemda_ros import scene as scene_mod
from mpemda_ros.problem import PlannerConfig, PlanningProblem, PlanResult, PlanStatus

NODE_NAME = 'mpemda_planner'
REPLAN_POLICIES = ('on_invalid', 'always')
#: Feed step of the published motion (metres of platform travel between two points).
FEED_STEP = 0.02
#: At most this many motion frames enter the whole-body clearance check of on_invalid.
BODY_CHECK_FRAMES = 120
#: Full (generation 2) garbage collections are not left to the interpreter, which runs them
#: in the middle of a plan (20-45 ms pauses, a few per 100 updates: the latency's p95):
#: the worker runs them once it has been idle this long after a plan (s) ...
IDLE_GC_AFTER = 0.2
#: ... or between two plans when the inputs never left it idle for this long (s).
FULL_GC_PERIOD = 10.0
#: A goal at least this far from every obstacle and wall (scene.distance) is not inside
#: one; nearer goals are checked obstacle by obstacle (m).
GOAL_FREE_DISTANCE = 1e-9

#: Reliable, transient local, depth 1: late joiners (RViz, controllers) get the last plan.
LATCHED_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Reliable, volatile, depth 1: the goal (RViz's goal tool publishes reliable).
GOAL_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: Reliable, volatile, depth 10: the streamed setpoints.
STREAM_QOS = QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)


def _float_range(low: float, high: float) -> List[FloatingPointRange]:
    return [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]


def _int_range(low: int, high: int) -> List[IntegerRange]:
    return [IntegerRange(from_value=int(low), to_value=int(high), step=1)]


#: name -> (default, description, floating range, integer range); defaults as
#: config/planner.yaml. Ranges are coarse bounds; the exact rules are in validate_settings.
PARAMETERS: Dict[str, Tuple[object, str, Optional[Tuple[float, float]],
                            Optional[Tuple[int, int]]]] = {
    'variant': ('ES3', 'planner: ' + ' '.join(pipeline.variants()), None, None),
    'n': (1.5, 'virtual small links per link (real, >= 1), Eq. 10-14', (1.0, 100.0), None),
    'n_sweep': ([1.0, 3.0, 0.1], '[start, stop, step] of the n grid that AUTO runs', None,
                None),
    'psi_max_deg': (40.0, 'design angle psi_max of the selection ranges (deg), below '
                    'psi_limit_deg', (0.0, 90.0), None),
    'psi_limit_deg': (42.5, 'hard limit on every joint deflection psi_i (deg)', (0.0, 180.0),
                      None),
    'link_length': (2.0, 'link length L (m), > 0', (0.0, 1000.0), None),
    'num_links': (8, 'number of links N', None, (1, 1000)),
    'clearance': (0.6, 'required minimum distance to the obstacles (m)', (0.0, 1000.0), None),
    'start': ([0.0, 0.0, 0.0], 'start point [x, y, z] (m); the platform feeds along +X; '
              'overrides the scene file', None, None),
    'straight_length': (7.0, 'straight run along +X before the planned part (m); overrides '
                        'the scene file', (0.0, 1000.0), None),
    'goal': ([20.0, 0.0, 0.0], 'goal [x, y, z] (m) used before any goal_pose; setting it '
             'replans to it', None, None),
    'scene_file': ('', 'scene YAML (shared/design.md format); empty: the installed '
                   'config/paper_scene.yaml', None, None),
    'frame_id': ('world', 'planning frame; messages in another frame are rejected (no tf2)',
                 None, None),
    'replan_policy': ('on_invalid', 'on_invalid: replan on new obstacles only when they make '
                      'the path or the arm violate the clearance; always: on every change',
                      None, None),
    'use_goal_orientation': (False, 'use the goal pose x axis as the approach direction '
                             '(ES2/VS2)', None, None),
    'aim_distance': ('squared', 'd_aim reading: squared (as printed) or euclidean', None,
                     None),
    'refine': (False, 'apply the J-optimal refinement to the planned path', None, None),
    'cloud.inflation': (0.1, 'radius added around every obstacle_cloud point (m)',
                        (0.0, 100.0), None),
    'cloud.voxel_size': (0.0, 'voxel size for downsampling obstacle_cloud (m); 0: off',
                         (0.0, 100.0), None),
    'cloud.timeout': (2.0, 'seconds without an obstacle_cloud after which the last cloud '
                      'is reported stale (WARN, it is kept); 0: never', (0.0, 3600.0), None),
    'cables.per_link': (3, 'cables per link', None, (1, 64)),
    'cables.radius': (0.15, 'radius of the cable holes on the discs (m), > 0', (0.0, 100.0),
                      None),
    'cables.disc_offset': (0.1, 'distance of the guide discs from the joint centre (m), > 0',
                           (0.0, 100.0), None),
    'feed_speed': (0.5, 'platform feed speed (m/s) that times the motion, > 0',
                   (0.0, 1000.0), None),
    'setpoint_rate': (20.0, 'rate of joint_setpoints and cable_commands (Hz), > 0',
                      (0.0, 1000.0), None),
    'stream_setpoints': (True, 'stream joint_setpoints and cable_commands', None, None),
}


def _finite_vector(value: object, length: int) -> Optional[Tuple[float, ...]]:
    try:
        vector = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        return None
    if len(vector) != length or not all(math.isfinite(v) for v in vector):
        return None
    return vector


def planner_config(settings: Dict[str, object]) -> PlannerConfig:
    """Return the PlannerConfig of a full set of parameter values."""
    return PlannerConfig(
        variant=str(settings['variant']), n=float(settings['n']),
        n_sweep=tuple(float(v) for v in settings['n_sweep']),
        psi_max_deg=float(settings['psi_max_deg']),
        psi_limit_deg=float(settings['psi_limit_deg']),
        link_length=float(settings['link_length']), num_links=int(settings['num_links']),
        clearance=float(settings['clearance']), aim_distance=str(settings['aim_distance']),
        refine=bool(settings['refine']),
        # The whole-body clearance is not part of what the path claims: computed once the
        # path is out (PlannerNode._accept), ~2.5 ms off the replanning latency.
        body_clearance=False)


def validate_settings(settings: Dict[str, object]) -> Optional[str]:
    """Return None when a full set of parameter values is valid, else the reason.

    The whole resulting configuration is checked (e.g. psi_max_deg against the current
    psi_limit_deg), through :meth:`PlannerConfig.validate` plus the node's own parameters.
    """
    for name in ('start', 'goal', 'n_sweep'):
        if _finite_vector(settings[name], 3) is None:
            return '%s must be 3 finite numbers, got %r' % (name, list(settings[name]))
    for name in ('n', 'psi_max_deg', 'psi_limit_deg', 'link_length', 'clearance',
                 'straight_length', 'cloud.inflation', 'cloud.voxel_size', 'cloud.timeout',
                 'cables.radius', 'cables.disc_offset', 'feed_speed', 'setpoint_rate'):
        if not math.isfinite(float(settings[name])):
            return '%s must be finite, got %r' % (name, settings[name])
    reason = pipeline.unknown_variant(str(settings['variant'])) or \
        planner_config(settings).validate()
    if reason:
        return reason
    for name in ('cables.radius', 'cables.disc_offset', 'feed_speed', 'setpoint_rate'):
        if float(settings[name]) <= 0.0:
            return '%s must be positive, got %g' % (name, settings[name])
    for name in ('straight_length', 'cloud.inflation', 'cloud.voxel_size', 'cloud.timeout'):
        if float(settings[name]) < 0.0:
            return '%s must be >= 0, got %g' % (name, settings[name])
    if int(settings['cables.per_link']) < 1:
        return 'cables.per_link must be >= 1, got %d' % settings['cables.per_link']
    if settings['replan_policy'] not in REPLAN_POLICIES:
        return 'replan_policy must be on_invalid or always, got %r' % (
            settings['replan_policy'],)
    if not str(settings['frame_id']):
        return 'frame_id must not be empty'
    return None


def load_base_scene(scene_file: str) -> scene_mod.Scene:
    """Load ``scene_file`` or, when it is empty, the installed paper scene."""
    return scene_mod.load_scene(scene_file or resources.default_scene_path())


@dataclasses.dataclass
class _Plan:
    """A published (good) plan and what streaming and the validity check need."""

    result: PlanResult
    problem: PlanningProblem
    motion: object
    displacements: np.ndarray      # (F, N, C)
    times: np.ndarray              # (F,)
    body_clearance: float          # on the BODY_CHECK_FRAMES subsample
    input_seq: int = 0             # input sequence number (version) planned with
    input_stamp_ns: int = 0        # stamp of the newest input planned with
    goal_stamp_ns: int = 0         # stamp of the goal planned to
    planning_started_ns: int = 0   # node clock when the worker took its input snapshot


def _stamp_ns(stamp: object) -> int:
    """Return a builtin_interfaces/Time as integer nanoseconds (0 for an unset stamp)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _time_msg(nanoseconds: int) -> Time:
    """Return the builtin_interfaces/Time of integer nanoseconds."""
    return Time(sec=int(nanoseconds // 1_000_000_000),
                nanosec=int(nanoseconds % 1_000_000_000))


class PlannerNode(Node):
    """The rclpy node ``mpemda_planner``: parameters, topics, services and the worker."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._declare_parameters()
        self._settings = {name: self.get_parameter(name).value for name in PARAMETERS}
        reason = validate_settings(self._settings)
        if reason:
            raise ValueError('invalid parameters: %s' % reason)
        self._base_scene = load_base_scene(str(self._settings['scene_file']))
        # Inputs: written by callbacks under the lock, read by the worker as a snapshot.
        self._goal = np.array(self._settings['goal'], dtype=float)
        self._goal_direction: Optional[np.ndarray] = None
        self._accepted_goal = (self._goal.copy(), None)
        self._marker_obstacles: Dict[conversions.MarkerKey, object] = {}
        self._cloud_points: Optional[np.ndarray] = None
        self._cloud_cache: Optional[tuple] = None    # (settings, points, PointCloud): worker
        self._version = 0              # bumped by every input change (input sequence number)
        self._preempt_version = 0      # bumped by the changes that cancel a running plan
        self._input_stamp_ns = self.get_clock().now().nanoseconds  # of the newest input
        self._input_received = time.perf_counter()  # when the newest input was accepted
        self._timing: Dict[str, float] = {}  # worker only: stage times of the last plan (ms)
        self._last_mark = 0.0              # worker only: perf_counter of the last stage mark
        self._deferred_log = ''            # worker only: an info line to log after the path
        self._goal_stamp_ns = self._input_stamp_ns  # of the goal (goal_pose or parameter)
        self._accepted_goal_stamp_ns = self._goal_stamp_ns
        self._cloud_received: Optional[float] = None  # monotonic time of the last cloud
        self._cloud_stale = False
        self._scene_warning = ''       # why the last scene_file reload failed, if it did
        self._kinds: Set[str] = set()  # what changed since the worker last looked
        self._cancel_requested = False
        self._planning = False
        self._gc_due = False                # a plan ran since the last full collection
        self._last_full_gc = time.monotonic()
        self._full_collections = 0          # run by the worker (tests and diagnostics)
        self._running_kinds: frozenset = frozenset()   # what the running plan answers
        self._stop = False
        self._last_attempt_ok = False
        self._plan: Optional[_Plan] = None
        self._stream_start = time.monotonic()
        self._last_diagnostics: Optional[DiagnosticArray] = None

        self._pub_path = self.create_publisher(Path, 'planned_path', LATCHED_QOS)
        self._pub_trajectory = self.create_publisher(JointTrajectory, 'joint_trajectory',
                                                     LATCHED_QOS)
        self._pub_markers = self.create_publisher(MarkerArray, 'planner_markers', LATCHED_QOS)
        self._pub_setpoints = self.create_publisher(JointState, 'joint_setpoints', STREAM_QOS)
        self._pub_cables = self.create_publisher(Float64MultiArray, 'cable_commands',
                                                 STREAM_QOS)
        self._pub_diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(PoseStamped, 'goal_pose', self._on_goal, GOAL_QOS)
        self.create_subscription(MarkerArray, 'obstacles', self._on_obstacles, LATCHED_QOS)
        self.create_subscription(PointCloud2, 'obstacle_cloud', self._on_cloud,
                                 qos_profile_sensor_data)
        self.create_service(Trigger, '~/replan', self._on_replan)
        self.create_service(Trigger, '~/cancel', self._on_cancel)
        self._stream_timer = self.create_timer(1.0 / float(self._settings['setpoint_rate']),
                                               self._on_stream_timer)
        self.create_timer(1.0, self._on_diagnostics_timer)
        self._watchdog_timer = self.create_timer(0.1, self._on_cloud_watchdog)
        self._update_timers()
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._worker = threading.Thread(target=self._run, name='mpemda_planner_worker',
                                        daemon=True)
        self._request('startup')
        self._worker.start()

    # ------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> None:
        for name, (default, description, float_range, int_range) in PARAMETERS.items():
            descriptor = ParameterDescriptor(name=name, description=description,
                                             read_only=False)
            if float_range is not None:
                descriptor.floating_point_range = _float_range(*float_range)
            if int_range is not None:
                descriptor.integer_range = _int_range(*int_range)
            self.declare_parameter(name, default, descriptor)

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        new = dict(self._settings)
        for param in params:
            if param.name not in PARAMETERS:
                return SetParametersResult(successful=False,
                                           reason='unknown parameter %s' % param.name)
            new[param.name] = param.value
        try:
            reason = validate_settings(new)
        except (TypeError, ValueError) as error:
            reason = str(error)
        base_scene = None
        # Setting scene_file (even to the same value) reloads the file; a file that is
        # missing or invalid now is refused and the last good scene stays.
        if reason is None and any(param.name == 'scene_file' for param in params):
            try:
                base_scene = load_base_scene(str(new['scene_file']))
            except (OSError, ValueError) as error:
                reason = 'cannot load scene_file %r: %s' % (new['scene_file'], error)
        if reason:
            self.get_logger().warning('parameter change refused: %s' % reason)
            return SetParametersResult(successful=False, reason=reason)
        rate_changed = float(new['setpoint_rate']) != float(self._settings['setpoint_rate'])
        with self._lock:
            if base_scene is not None:
                self._base_scene = base_scene
                self._scene_warning = ''
            if any(param.name == 'goal' for param in params):  # even when unchanged
                self._goal = np.array(new['goal'], dtype=float)
                self._goal_direction = None
                self._goal_stamp_ns = self.get_clock().now().nanoseconds
            self._settings = new
            self._request_locked('params')
        if rate_changed:
            self.destroy_timer(self._stream_timer)
            self._stream_timer = self.create_timer(1.0 / float(new['setpoint_rate']),
                                                   self._on_stream_timer)
        self._update_timers()
        return SetParametersResult(successful=True)

    def _update_timers(self) -> None:
        """Run the stream timer only while streaming, the cloud watchdog only while watching.

        Every executor wake-up holds the GIL for ~0.7 ms (rclpy's Python executor), time
        the worker loses while planning: an idle node wakes once a second, not 31 times.
        Executor thread only (construction, parameter and cloud callbacks, the watchdog).
        """
        with self._lock:
            streaming = bool(self._settings['stream_setpoints'])
            watching = float(self._settings['cloud.timeout']) > 0.0 and \
                self._cloud_received is not None and not self._cloud_stale
        for timer, wanted in ((self._stream_timer, streaming),
                              (self._watchdog_timer, watching)):
            if wanted and timer.is_canceled():
                timer.reset()
            elif not wanted and not timer.is_canceled():
                timer.cancel()

    # ------------------------------------------------------------------ callbacks
    def _request_locked(self, kind: str, stamp_ns: int = 0) -> None:
        # Every accepted input gets the next sequence number; goals, parameters and
        # ~/replan preempt a running plan. An obstacle update preempts only a plan that was
        # not itself started for obstacles: the restarted plan then covers obstacle changes,
        # so at sensor rates (50 Hz) plans are preempted once at most instead of never
        # finishing; a result is checked against the newest obstacles before it is published.
        self._version += 1
        if kind != 'obstacles' or (self._planning and 'obstacles' not in self._running_kinds):
            self._preempt_version += 1
        self._input_stamp_ns = stamp_ns or self.get_clock().now().nanoseconds
        self._input_received = time.perf_counter()
        self._kinds.add(kind)
        self._wake.notify_all()

    def _request(self, kind: str) -> None:
        with self._lock:
            self._request_locked(kind)

    def _convert(self, what: str, function, *args):
        """Return ``function(*args)``, or None after rejecting the input with the reason."""
        try:
            return function(*args)
        except conversions.ConversionError as error:
            self._reject(what, str(error))
        except Exception as error:  # noqa: B902  a conversion bug must not kill the callback
            self._reject(what, 'cannot convert: %r' % (error,))
        return None

    def _reject(self, what: str, reason: str, level: str = 'WARN') -> None:
        """Log a rejected input and report it on /diagnostics; the plan stays as it is."""
        self.get_logger().warning('%s rejected: %s' % (what, reason))
        self._publish_diagnostics(level, '%s rejected: %s' % (what, reason),
                                  input_warning=reason)

    def _on_goal(self, msg: PoseStamped) -> None:
        with self._lock:
            frame_id = str(self._settings['frame_id'])
            use_orientation = bool(self._settings['use_goal_orientation'])
        converted = self._convert('goal_pose', conversions.goal_from_pose_stamped, msg,
                                  frame_id, use_orientation)
        if converted is None:
            return
        goal, direction = converted
        with self._lock:
            self._goal, self._goal_direction = goal, direction
            self._goal_stamp_ns = _stamp_ns(msg.header.stamp) or \
                self.get_clock().now().nanoseconds
            self._request_locked('goal', self._goal_stamp_ns)

    def _on_obstacles(self, msg: MarkerArray) -> None:
        with self._lock:
            frame_id = str(self._settings['frame_id'])
            current = self._marker_obstacles
        converted = self._convert('obstacles', conversions.apply_marker_array, current, msg,
                                  frame_id)
        if converted is None:
            return
        updated, warnings = converted
        for warning in warnings:
            self._reject('obstacles marker', warning)
        unchanged = updated.keys() == current.keys() and all(
            updated[key] is current[key] for key in updated)
        if unchanged:
            return  # e.g. only rejected markers: keep the warning as the last status
        stamp = max((_stamp_ns(m.header.stamp) for m in msg.markers), default=0)
        with self._lock:
            self._marker_obstacles = updated
            self._request_locked('obstacles', stamp)

    def _on_cloud(self, msg: PointCloud2) -> None:
        with self._lock:
            frame_id = str(self._settings['frame_id'])
        converted = self._convert('obstacle_cloud', conversions.pointcloud2_to_xyz, msg,
                                  frame_id)
        if converted is None:
            return
        points, dropped = converted
        if len(points) == 0:
            # A sensor dropout must not erase obstacles: keep the previous cloud.
            self._reject('obstacle_cloud', 'empty cloud (%d points, %d non-finite); the '
                         'previous cloud is kept' % (msg.width * msg.height, dropped))
            return
        if dropped:
            self.get_logger().debug('obstacle_cloud: dropped %d non-finite points' % dropped)
        with self._lock:
            self._cloud_points = points
            self._cloud_received = time.monotonic()
            resumed, self._cloud_stale = self._cloud_stale, False
            self._request_locked('obstacles', _stamp_ns(msg.header.stamp))
        self._update_timers()
        if resumed:
            self.get_logger().info('obstacle_cloud resumed')

    def _on_cloud_watchdog(self) -> None:
        """Report a cloud publisher that stopped: WARN 'cloud stale', the cloud is kept."""
        with self._lock:
            timeout = float(self._settings['cloud.timeout'])
            received = self._cloud_received
            if timeout <= 0.0 or received is None or self._cloud_stale:
                return
            age = time.monotonic() - received
            if age <= timeout:
                return
            self._cloud_stale = True
        self._update_timers()  # stopped until the next cloud
        reason = ('no obstacle_cloud for %.1f s (cloud.timeout %g s); the last cloud is kept'
                  % (age, timeout))
        self.get_logger().warning('cloud stale: %s' % reason)
        self._publish_diagnostics('WARN', 'cloud stale: %s' % reason, input_warning=reason)

    def _on_replan(self, request: Trigger.Request, response: Trigger.Response
                   ) -> Trigger.Response:
        self._request('replan')
        response.success = True
        response.message = 'replanning with the newest inputs'
        return response

    def _on_cancel(self, request: Trigger.Request, response: Trigger.Response
                   ) -> Trigger.Response:
        with self._lock:
            running = self._planning
            if running:
                self._cancel_requested = True
        response.success = running
        response.message = 'cancelling the running plan' if running else 'no plan running'
        return response

    # ------------------------------------------------------------------ worker
    def stop(self, timeout: float = 0.5) -> None:
        """Stop the worker (cancels a running plan) and wait up to ``timeout`` seconds."""
        with self._lock:
            self._stop = True
            self._wake.notify_all()
        if self._worker.is_alive() and self._worker is not threading.current_thread():
            self._worker.join(timeout)

    def worker_alive(self) -> bool:
        """Return whether the worker thread still runs."""
        return self._worker.is_alive()

    def _snapshot(self) -> dict:
        return {
            'version': self._version, 'preempt': self._preempt_version,
            'input_stamp_ns': self._input_stamp_ns, 'goal_stamp_ns': self._goal_stamp_ns,
            'planning_started_ns': self.get_clock().now().nanoseconds,
            'received': self._input_received, 'woken': time.perf_counter(),
            'settings': dict(self._settings),
            'base_scene': self._base_scene, 'goal': self._goal.copy(),
            'goal_direction': None if self._goal_direction is None
            else self._goal_direction.copy(),
            'markers': tuple(self._marker_obstacles.values()),
            'cloud': self._cloud_points}

    def _run(self) -> None:
        while True:
            idle = False
            with self._wake:
                while not self._stop and not self._kinds:
                    if not self._gc_due:
                        self._wake.wait()
                    elif not self._wake.wait(IDLE_GC_AFTER) and not self._kinds:
                        idle = True     # no input for IDLE_GC_AFTER after a plan
                        break
                if self._stop:
                    return
                if not idle:
                    kinds, self._kinds = self._kinds, set()
                    self._running_kinds = frozenset(kinds)
                    snap = self._snapshot()
                    self._cancel_requested = False
                    self._planning = True
            if idle:
                self._collect_garbage()   # outside the lock: callbacks need not wait
                continue
            try:
                self._handle(kinds, snap)
            except Exception as error:  # noqa: B902  the worker must survive anything
                if self._stop:
                    return  # shutting down: publishers may already be gone
                self._report_internal_error(error)
            finally:
                self._flush_log()
                with self._lock:
                    self._planning = False
                self._gc_due = True
                if time.monotonic() - self._last_full_gc > FULL_GC_PERIOD:
                    self._collect_garbage()   # never idle: between plans, at most every 10 s

    def _collect_garbage(self) -> None:
        """Run a full garbage collection (worker thread; see IDLE_GC_AFTER)."""
        gc.collect()
        self._gc_due = False
        self._last_full_gc = time.monotonic()
        self._full_collections += 1

    def _flush_log(self) -> None:
        """Log the message deferred until the path is published (worker thread only)."""
        text, self._deferred_log = self._deferred_log, ''
        if text:
            self.get_logger().info(text)

    def _report_internal_error(self, error: Exception) -> None:
        try:
            self.get_logger().error('planning failed unexpectedly: %r; the last plan stays '
                                    'published' % (error,))
            self._last_attempt_ok = False
            self._publish_diagnostics('ERROR', 'internal error: %r' % (error,))
        except Exception:  # noqa: B902  never let a report kill the worker
            pass

    def _stale(self, preempt: int) -> bool:
        # Read without the lock: planners call this at every step; a torn read is harmless.
        return self._stop or self._cancel_requested or self._preempt_version != preempt

    def _cloud_obstacle(self, points: np.ndarray, settings: dict) -> scene_mod.PointCloud:
        """Return the PointCloud of a received cloud, built (KD-tree) once per message.

        Goal-only replans and the late-obstacle check reuse it (worker thread only).
        """
        key = (float(settings['cloud.inflation']), float(settings['cloud.voxel_size']))
        cached = self._cloud_cache
        if cached is not None and cached[0] == key and cached[1] is points:
            return cached[2]
        cloud = scene_mod.PointCloud(points=points, inflation=key[0], voxel_size=key[1],
                                     name='obstacle_cloud')
        self._cloud_cache = (key, points, cloud)
        return cloud

    def _build_scene(self, snap: dict) -> scene_mod.Scene:
        settings = snap['settings']
        base = snap['base_scene']
        obstacles = tuple(base.obstacles) + tuple(snap['markers'])
        if snap['cloud'] is not None:
            obstacles += (self._cloud_obstacle(snap['cloud'], settings),)
        return base.replace(obstacles=obstacles, start=np.array(settings['start'], float),
                            straight_length=float(settings['straight_length']),
                            goal=snap['goal'], frame_id=str(settings['frame_id']))

    def _reload_scene_file(self, snap: dict) -> None:
        """Reload scene_file for ``~/replan``; a missing or invalid file keeps the last scene."""
        name = str(snap['settings']['scene_file'])
        try:
            base = load_base_scene(name)
        except (OSError, ValueError) as error:
            reason = 'cannot reload scene_file %r: %s; the last good scene is kept' % (
                name, error)
            with self._lock:
                self._scene_warning = reason
            self._reject('scene_file', reason)
            return
        with self._lock:
            if str(self._settings['scene_file']) == name:
                self._base_scene = base
                self._scene_warning = ''
        snap['base_scene'] = base

    def _goal_problem(self, scene: scene_mod.Scene, goal: np.ndarray) -> Optional[str]:
        """Return why the goal cannot be planned to (inside an obstacle or a wall), or None."""
        if float(scene.distance(goal.reshape(1, 3))[0]) > GOAL_FREE_DISTANCE:
            return None  # clear of everything: one stacked evaluation, no names needed
        distances = scene.distances_by_obstacle(goal.reshape(1, 3))[0]
        names = [getattr(o, 'name', '') or type(o).__name__ for o in scene.obstacles] + \
            [getattr(w, 'name', '') or 'wall %d' % i for i, w in enumerate(scene.walls)]
        inside = [names[i] for i in np.flatnonzero(distances <= 0.0)]
        if not inside:
            return None
        walls = set(names[len(scene.obstacles):])
        where = 'outside the walls' if inside[0] in walls else 'inside an obstacle'
        return 'goal %s is %s (%s)' % (np.round(goal, 4).tolist(), where, ', '.join(inside))

    def _mark(self, stage: str) -> None:
        """Record the time since the previous mark as ``stage`` (ms, worker thread only)."""
        now = time.perf_counter()
        self._timing[stage] = self._timing.get(stage, 0.0) + (now - self._last_mark) * 1e3
        self._last_mark = now

    def _handle(self, kinds: Set[str], snap: dict) -> None:
        preempt, settings = snap['preempt'], snap['settings']
        self._timing = {'wake': (snap['woken'] - snap['received']) * 1e3}
        self._last_mark = snap['woken']
        if 'replan' in kinds:
            self._reload_scene_file(snap)
        scene = self._build_scene(snap)
        goal = snap['goal']
        if self._stale(preempt):
            self._requeue(kinds)
            return
        if kinds == {'obstacles'} and settings['replan_policy'] == 'on_invalid' and \
                self._plan is not None and self._last_attempt_ok:
            reason = self._violation(scene, settings)
            self._mark('check')
            if reason is None:
                self._publish_diagnostics('OK', 'SUCCEEDED: plan still valid for the new '
                                          'obstacles', result=self._plan.result)
                return
            # Logged once the path is out (or the attempt ended): logging costs ~1 ms.
            self._deferred_log = 'replanning: %s' % reason
        reason = self._goal_problem(scene, goal)
        if reason:
            self._flush_log()
            self._reject_goal(snap, reason)
            return
        problem = PlanningProblem(scene=scene, start=np.array(settings['start'], float),
                                  goal=goal, straight_length=float(settings['straight_length']),
                                  config=planner_config(settings),
                                  goal_direction=snap['goal_direction'])
        self._mark('prepare')
        result = pipeline.plan(problem, cancel=lambda: self._stale(preempt))
        self._mark('plan')
        if not result.succeeded:
            self._flush_log()  # before the outcome's own log lines
        if self._stop:
            return
        if self._preempt_version != preempt:
            self._requeue(kinds)  # a newer goal, parameter or replan: drop, plan again
            return
        if result.status is PlanStatus.CANCELLED or self._cancel_requested:
            self._flush_log()
            self._last_attempt_ok = False
            self.get_logger().warning('plan cancelled; the last plan stays published')
            self._publish_diagnostics('WARN', 'CANCELLED: cancelled by ~/cancel', result=result)
            return
        if not result.succeeded:
            self._last_attempt_ok = False
            if 'goal' in kinds:
                self._restore_goal(snap['version'])
            self.get_logger().warning(
                'plan %s: %s; the last plan stays published' % (result.status.value,
                                                                result.reason))
            self._publish_diagnostics('ERROR', '%s: %s' % (result.status.value, result.reason),
                                      result=result)
            return
        self._accept(problem, result, settings, snap, kinds)

    def _requeue(self, kinds: Set[str]) -> None:
        with self._lock:
            self._kinds |= kinds
            self._wake.notify_all()

    def _restore_goal(self, version: int) -> None:
        # A goal that cannot be planned to is forgotten, so that later obstacle updates
        # do not retry it; unless a newer input arrived meanwhile.
        with self._lock:
            if self._version == version:
                self._goal = self._accepted_goal[0].copy()
                self._goal_direction = self._accepted_goal[1]
                self._goal_stamp_ns = self._accepted_goal_stamp_ns

    def _reject_goal(self, snap: dict, reason: str) -> None:
        self._restore_goal(snap['version'])
        self._last_attempt_ok = self._plan is not None
        self._reject('goal', reason, level='ERROR')

    def _violation(self, scene: scene_mod.Scene, settings: dict) -> Optional[str]:
        """Return why the current plan violates its clearance in ``scene``, or None."""
        plan = self._plan
        clearance = float(settings['clearance'])
        d_path = evaluation.path_min_distance(scene, plan.result.path)
        if d_path < clearance - 1e-9:
            return 'new obstacles: path clearance %.3f < %.3f' % (d_path, clearance)
        d_body = self._body_clearance(scene, plan.motion)
        limit = min(clearance, plan.body_clearance) - 1e-6
        if d_body < limit:
            return 'new obstacles: arm clearance %.3f < %.3f' % (d_body, limit + 1e-6)
        return None

    @staticmethod
    def _body_clearance(scene: scene_mod.Scene, motion: object) -> float:
        joints = np.asarray(motion.joints)
        step = max(1, int(math.ceil(len(joints) / BODY_CHECK_FRAMES)))
        frames = np.concatenate([joints[::step], joints[-1:]])
        return float(follow.body_clearance(scene, frames))

    def _accept(self, problem: PlanningProblem, result: PlanResult, settings: dict,
                snap: dict, kinds: Set[str]) -> None:
        config = problem.config
        arm = follow.ArmModel(num_links=config.num_links, link_length=config.link_length)
        try:
            motion = follow.compute_motion(result.path, arm, problem.straight_length,
                                           feed_step=FEED_STEP)
        except ValueError as error:
            self._flush_log()
            self.get_logger().error('no motion for the planned path: %s' % error)
            motion = None
        self._mark('motion')
        # The invariant: what will be published keeps the limits the result claims,
        # recomputed independently of the planner (mpemda_ros.invariants).
        violations = invariants.check_plan(problem, result, motion)
        self._mark('invariants')
        if violations:
            self._invariant_violated(problem, result, snap, kinds, violations)
            return
        if self._version != snap['version'] and self._preempt_version == snap['preempt']:
            # Obstacles arrived while planning: the result must also clear the newest ones.
            newest = self._build_scene(self._obstacle_snapshot(problem.goal))
            late = invariants.check_plan(dataclasses.replace(problem, scene=newest), result,
                                         motion)
            if late:
                self._flush_log()
                self.get_logger().info('replanning: the plan violates obstacles that '
                                       'arrived while planning: %s' % '; '.join(late))
                self._requeue(kinds | {'obstacles'})
                return
        if self._preempt_version != snap['preempt'] and not self._stop:
            self._requeue(kinds)  # stale while post-processing
            return
        # The path first: it is what clients wait for (and what the replanning latency is
        # measured to); the streaming arrays, the body clearance kept for the next validity
        # check, the trajectory and the markers follow. Once the path is out the plan is
        # finished even if a newer input arrives meanwhile (the worker then plans that), so
        # that joint_trajectory and planner_markers always match planned_path.
        frame_id = str(settings['frame_id'])
        self._publish_path(result, frame_id, int(snap['input_stamp_ns']))
        self._mark('path')
        self._timing['input_to_path'] = (self._last_mark - snap['received']) * 1e3
        self._flush_log()
        metrics = result.metrics
        if metrics is not None and math.isnan(metrics.min_body_clearance):
            # The guaranteed whole-body clearance of the plan (for /diagnostics), now that
            # the path is out: the same evaluation plan() makes with body_clearance.
            try:
                body = sweep.sweep_limits(result.path, arm, problem.straight_length,
                                          scene=problem.scene).min_body_clearance
            except ValueError:      # cannot happen for a path whose motion was computed
                body = math.nan
            result.metrics = dataclasses.replace(metrics, min_body_clearance=float(body))
        model = cables.CableModel(per_link=int(settings['cables.per_link']),
                                  radius=float(settings['cables.radius']),
                                  disc_offset=float(settings['cables.disc_offset']))
        displacements = np.asarray(
            cables.slider_displacements(motion.alpha, motion.theta, model))
        times = np.asarray(motion.time_from_start(float(settings['feed_speed'])), float)
        plan = _Plan(result=result, problem=problem, motion=motion,
                     displacements=displacements, times=times,
                     body_clearance=self._body_clearance(problem.scene, motion),
                     input_seq=int(snap['version']), input_stamp_ns=int(snap['input_stamp_ns']),
                     planning_started_ns=int(snap['planning_started_ns']),
                     goal_stamp_ns=int(snap['goal_stamp_ns']))
        self._publish_plan(plan, frame_id)
        with self._lock:
            self._plan = plan
            self._accepted_goal = (np.asarray(problem.goal, float).copy(),
                                   problem.goal_direction)
            self._accepted_goal_stamp_ns = plan.goal_stamp_ns
            self._stream_start = time.monotonic()
        self._last_attempt_ok = True
        m = result.metrics
        self.get_logger().info(
            'plan %s: variant %s, n %s, P_long %.3f m, max psi %.2f deg, min d_obs %.3f m, '
            'J x 100 %.3f, %.1f ms' % (result.status.value, result.variant,
                                       'n/a' if result.n is None else '%g' % result.n,
                                       m.P_long, m.max_psi_deg, m.min_d_obs, m.J100,
                                       result.planning_ms))
        self._mark('after_path')
        self._publish_diagnostics('OK', 'SUCCEEDED', result=result, timing=self._timing)

    def _obstacle_snapshot(self, goal: np.ndarray) -> dict:
        with self._lock:
            snap = self._snapshot()
        snap['goal'] = goal
        return snap

    def _invariant_violated(self, problem: PlanningProblem, result: PlanResult, snap: dict,
                            kinds: Set[str], violations: List[str]) -> None:
        """Report a result that breaks its own claims; it is never published."""
        self._flush_log()
        self._last_attempt_ok = False
        if 'goal' in kinds:
            self._restore_goal(snap['version'])
        text = '; '.join(violations)
        self.get_logger().error('plan %s by %s NOT published: invariant violated: %s; the '
                                'last plan stays published' % (result.status.value,
                                                               result.variant, text))
        self._publish_diagnostics('ERROR', 'INVARIANT_VIOLATED: %s' % text, result=result)

    def _publish(self, publisher: object, msg: object) -> None:
        # Ctrl-C/SIGTERM shut the context down asynchronously (rclpy's signal handler),
        # possibly while a callback or the worker publishes: that is not an error.
        try:
            publisher.publish(msg)
        except Exception:  # noqa: B902  rclpy raises RCLError (private type) here
            if self.context.ok():
                raise

    def _publish_path(self, result: PlanResult, frame_id: str, input_stamp_ns: int) -> None:
        # The path's stamp is the stamp of the newest input the plan answers (the header
        # stamp of that goal_pose, obstacles or obstacle_cloud message; the node's clock at
        # receipt for a parameter change or ~/replan): clients can tell what it answers.
        self._publish(self._pub_path, conversions.path_to_msg(
            result.path, frame_id, _time_msg(input_stamp_ns)))

    def _publish_plan(self, plan: _Plan, frame_id: str) -> None:
        """Publish the trajectory and the markers of a plan whose path is published."""
        self._publish(self._pub_trajectory, conversions.joint_trajectory_msg(
            plan.motion.joint_names, plan.motion.positions, plan.times, frame_id))
        self._publish(self._pub_markers, conversions.planner_markers_msg(
            plan.problem.scene.obstacles, plan.result.path, plan.motion.joints[-1], frame_id,
            self.get_clock().now().to_msg()))

    def _on_stream_timer(self) -> None:
        with self._lock:
            plan, start = self._plan, self._stream_start
            streaming = bool(self._settings['stream_setpoints'])
        if plan is None or not streaming:
            return
        # Hold the final setpoint after the end of the motion.
        elapsed = time.monotonic() - start
        index = int(np.clip(np.searchsorted(plan.times, elapsed, side='right') - 1, 0,
                            len(plan.times) - 1))
        stamp = self.get_clock().now().to_msg()
        self._publish(self._pub_setpoints, conversions.joint_state_msg(
            plan.motion.joint_names, plan.motion.positions[index], stamp))
        self._publish(self._pub_cables, conversions.cable_commands_msg(plan.displacements[index]))

    def _publish_diagnostics(self, level: str, message: str,
                             result: Optional[PlanResult] = None,
                             input_warning: str = '',
                             timing: Optional[Dict[str, float]] = None) -> None:
        if result is None and self._plan is not None:
            result = self._plan.result
        values: Dict[str, object] = {'status': '', 'reason': '', 'variant': '', 'n': '',
                                     'P_long': '', 'max_psi_deg': '', 'min_d_obs': '',
                                     'J': '', 'J100': '', 'planning_ms': ''}
        if result is not None:
            values.update(status=result.status.value, reason=result.reason,
                          variant=result.variant, n=result.n, planning_ms=result.planning_ms)
            if result.metrics is not None:
                m = result.metrics
                values.update(P_long=m.P_long, max_psi_deg=m.max_psi_deg,
                              min_d_obs=m.min_d_obs, J=m.J, J100=m.J100,
                              min_body_clearance=m.min_body_clearance)
            if 'J_before' in result.info:
                # The J-optimal refinement (refine: true): J x 100 before and after it.
                values.update(J100_before_refine=result.info['J_before'],
                              J100_after_refine=result.info['J_after'],
                              refine_ms=result.info.get('refine_ms', ''),
                              refine_reason=result.info.get('refine_reason', ''))
        plan = self._plan
        values['plan_published'] = plan is not None
        if plan is not None:
            # Which inputs the published plan answers (see _publish_plan).
            values.update(plan_input_seq=plan.input_seq,
                          plan_input_stamp_ns=plan.input_stamp_ns,
                          plan_planning_started_ns=plan.planning_started_ns,
                          plan_goal_stamp_ns=plan.goal_stamp_ns)
        values['cloud_stale'] = self._cloud_stale
        if self._scene_warning:
            values['scene_warning'] = self._scene_warning
        if input_warning:
            values['input_warning'] = input_warning
        if timing:
            # Where the node's time went for this plan (ms, worker clock): from accepting
            # the input to the published path, and each stage (docs/interface.md).
            values['input_to_path_ms'] = timing.get('input_to_path', '')
            values['stages_ms'] = ', '.join('%s %.2f' % (k, v) for k, v in timing.items()
                                            if k != 'input_to_path')
        msg = conversions.diagnostics_msg(level, message, values,
                                          stamp=self.get_clock().now().to_msg())
        self._last_diagnostics = msg
        self._publish(self._pub_diagnostics, msg)

    def _on_diagnostics_timer(self) -> None:
        last = self._last_diagnostics
        if last is not None:
            # A fresh message: the worker may be publishing ``last`` right now.
            self._publish(self._pub_diagnostics, DiagnosticArray(
                header=Header(stamp=self.get_clock().now().to_msg()), status=last.status))


#: Signals that stop the node; set by :func:`_on_stop_signal` (main thread only).
_STOP_SIGNALS: List[int] = []
#: Longest wait for the worker at exit (s); a plan that does not notice the stop flag
#: within it (a long non-cancellable evaluation) is abandoned, see :func:`main`.
WORKER_JOIN_TIMEOUT = 0.3
#: Longest sleep of the main loop in ``spin_once`` (s): bounds the reaction to a signal.
SPIN_PERIOD = 0.05
#: Third threshold of gc.set_threshold that keeps the interpreter from full collections.
GC_NO_AUTOMATIC_FULL = 1 << 30


def _on_stop_signal(signum: int, frame: object) -> None:
    """Record SIGINT/SIGTERM; the main loop of :func:`main` then stops in order."""
    _STOP_SIGNALS.append(signum)


def main(args: Optional[List[str]] = None, exit_process: bool = True) -> int:
    """Run the node until Ctrl-C or SIGTERM; exit with code 0 on a clean stop, 1 on bad input.

    Shutdown is done in this (main) thread, in order: rclpy's own signal handlers are not
    installed (they shut the context down from another thread while the executor waits or
    a callback publishes, which on Jazzy occasionally crashes the process with SIGSEGV);
    Python handlers only record the signal, the spin loop notices it within
    :data:`SPIN_PERIOD`, then the worker is stopped, the executor shut down, the node
    destroyed and rclpy shut down. Then the process ends with ``os._exit`` after flushing
    its output (``exit_process``; False returns the exit code instead, for embedding).
    """
    del _STOP_SIGNALS[:]
    previous = {signum: signal.signal(signum, _on_stop_signal)
                for signum in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = SingleThreadedExecutor()
    code = 0
    thresholds = gc.get_threshold()
    try:
        node = PlannerNode()
        executor.add_node(node)
        # Everything made so far (modules, message classes, the node) lives as long as the
        # process: keep it out of the cyclic garbage collector. Else a full collection
        # scans those ~65 000 objects every few updates, a 25-75 ms pause of the worker
        # (measured: p95 of the GC time per update 26-32 ms, after freezing 0.7 ms).
        gc.collect()
        gc.freeze()
        # No automatic full collections: the worker runs them when idle (IDLE_GC_AFTER).
        gc.set_threshold(thresholds[0], thresholds[1], GC_NO_AUTOMATIC_FULL)
        while not _STOP_SIGNALS and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_PERIOD)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError, ParameterException) as error:
        if node is not None:
            raise
        # Bad parameters or scene file at startup: a clear message, no traceback.
        sys.stderr.write('%s: cannot start: %s\n' % (NODE_NAME, error))
        code = 1
    finally:
        gc.set_threshold(*thresholds)     # as before (main() may be embedded)
        if node is not None:
            node.stop(WORKER_JOIN_TIMEOUT)
        executor.shutdown(timeout_sec=0.2)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    # Everything is shut down; finalizing the interpreter and the DDS library's static
    # objects would take another 0.3-1 s on a loaded machine (and run beside a worker
    # still inside a non-cancellable computation): end the process now.
    sys.stdout.flush()
    sys.stderr.flush()
    if exit_process:
        os._exit(code)
    return code


if __name__ == '__main__':
    sys.exit(main())
