"""
The rclpy shell of the node: parameters, topics, services, timers, threads and main().

Everything that decides is plain Python in the other modules of this package; this module
wires it to rclpy. Subscription, service and parameter callbacks run in the executor, one
at a time (the node's default callback group), and only convert messages
(:mod:`mpemda_ros.conversions`), store the newest inputs
(:class:`~mpemda_ros.node.inputs.InputStore`) and wake the worker
(:class:`~mpemda_ros.node.worker.Worker`); they never plan (but ``~/plan``, below).
Setpoints are streamed by an executor timer from arrays the worker prepared
(:class:`~mpemda_ros.node.planning.Plan`).

Parameters: the pre-set callback (:meth:`PlannerShell._coerce_parameters`) gives a whole
number for a double as that double; the on-set callback
(:meth:`PlannerShell._check_parameters`) only validates; the post-set callback
(:meth:`PlannerShell._apply_parameters`) applies the change (base scene, goal, timers) and
asks for a new plan.

:class:`PlannerShell` is the interface itself, shared by :class:`PlannerNode` (an rclpy
``Node`` that creates it at construction) and the managed node
(:mod:`mpemda_ros.node.managed`, a ``LifecycleNode`` that creates it at configure).
``~/plan`` (nav_msgs/GetPlan) plans in its own callback group, beside the other callbacks
in :func:`main`'s two-thread executor, and publishes nothing.
"""

import collections
import copy
import gc
import os
import signal
import sys
import threading
import time
from typing import Dict, List, Optional, Sequence

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from mpemda_ros import conversions, urdf
from mpemda_ros.node import execution, parameters, planning
from mpemda_ros.node.inputs import InputStore
from mpemda_ros.node.parameters import NODE_NAME
from mpemda_ros.node.worker import GC_NO_AUTOMATIC_FULL, Worker
from nav_msgs.msg import Path
from nav_msgs.srv import GetPlan
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import InvalidHandle, ParameterException
from rclpy.executors import (ConditionReachedException, ExternalShutdownException,
                             MultiThreadedExecutor, ShutdownException, TimeoutException)
from rclpy.guard_condition import GuardCondition
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.qos_overriding_options import QoSOverridingOptions, QoSPolicyKind
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64MultiArray, Header, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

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
#: Reliable, volatile, depth 10: ``obstacles`` from any reliable publisher (a perception
#: node's default QoS); depth 10 because marker arrays are incremental (ADD/DELETE by id).
OBSTACLES_QOS = STREAM_QOS
#: The policies of every topic that parameters ``qos_overrides.<topic>.<publisher|
#: subscription>.<policy>`` override at start-up (rclpy declares them read-only).
QOS_OVERRIDES = QoSOverridingOptions(policy_kinds=(
    QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH, QoSPolicyKind.RELIABILITY,
    QoSPolicyKind.DURABILITY))
#: The same for the second, transient local ``obstacles`` subscription
#: (``qos_overrides.<topic>.subscription_latched.<policy>``).
QOS_OVERRIDES_LATCHED = QoSOverridingOptions(policy_kinds=QOS_OVERRIDES.policy_kinds,
                                             entity_id='latched')
#: How many obstacles messages are remembered to drop the second copy of a sample that both
#: obstacles subscriptions receive (a transient local publisher matches both).
OBSTACLES_SEEN = 64


def own_qos(profile: QoSProfile) -> QoSProfile:
    """
    Return a copy of a shared profile for one publisher or subscription.

    rclpy applies the ``qos_overrides.*`` parameters to the profile object it is given, in
    place (``qos_overriding_options._override_qos_policy_with_param``): the module's
    profiles and rclpy's ``qos_profile_sensor_data`` must not carry one node's overrides
    into the next node of the process.
    """
    return copy.copy(profile)


def _stamp_ns(stamp: Time) -> int:
    """Return a builtin_interfaces/Time as integer nanoseconds (0 for an unset stamp)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _time_msg(nanoseconds: int) -> Time:
    """Return the builtin_interfaces/Time of integer nanoseconds."""
    return Time(sec=int(nanoseconds // 1_000_000_000),
                nanosec=int(nanoseconds % 1_000_000_000))


class _NodeOutput(planning.Output):
    """The pipeline's output as messages on the node's publishers and lines in its log."""

    def __init__(self, node: 'PlannerShell', store: InputStore) -> None:
        super().__init__(store)
        self._node = node
        self._logger = node.get_logger()
        self.last_diagnostics: Optional[DiagnosticArray] = None
        # As diagnostic_updater names a node's statuses: the fully qualified node name
        # without its leading slash, so that two namespaced planners are told apart.
        self.status_name = '%s: plan' % node.get_fully_qualified_name().lstrip('/')
        self.pub_path = node.make_publisher(Path, 'planned_path', LATCHED_QOS)
        self.pub_trajectory = node.make_publisher(JointTrajectory, 'joint_trajectory',
                                                  LATCHED_QOS)
        self.pub_markers = node.make_publisher(MarkerArray, 'planner_markers', LATCHED_QOS)
        self.pub_setpoints = node.make_publisher(JointState, 'joint_setpoints', STREAM_QOS)
        self.pub_cables = node.make_publisher(Float64MultiArray, 'cable_commands', STREAM_QOS)
        self.pub_diagnostics = node.make_publisher(DiagnosticArray, '/diagnostics', STREAM_QOS)
        # robot_state_publisher and RViz: the arm's URDF (latched) and its played motion.
        self.pub_description = node.make_publisher(String, 'robot_description', LATCHED_QOS)
        self.pub_joint_states = node.make_publisher(JointState, 'joint_states', STREAM_QOS)
        self._description: Optional[str] = None

    def publish(self, publisher: object, msg: object) -> None:
        """
        Publish ``msg``; a publisher whose context is already shut down is not an error.

        Publishing on a shut-down context raises rclpy's RCLError ("publisher's context is
        invalid", e.g. ros-visualization/interactive_markers issue 88). It happens here
        when :func:`main` shuts rclpy down while a worker that did not stop within
        WORKER_JOIN_TIMEOUT still finishes a plan, and when the node runs in a process whose
        context is shut down from another thread (rclpy's own signal handlers, if that
        process installed them; see :func:`main`).
        """
        try:
            publisher.publish(msg)
        except Exception:  # noqa: B902  rclpy raises RCLError (private type) here
            if self._node.context.ok():
                raise

    def now(self) -> Time:
        """Return the node clock as a stamp."""
        return self._node.get_clock().now().to_msg()

    def log(self, level: str, text: str) -> None:
        """
        Log ``text`` with the node's logger.

        One call per severity: rclpy's logger keys its state on the calling line and
        raises ValueError when one line logs at two severities.
        """
        if level == 'error':
            self._logger.error(text)
        elif level == 'warning':
            self._logger.warning(text)
        elif level == 'info':
            self._logger.info(text)
        else:
            self._logger.debug(text)

    def diagnostics(self, level: str, message: str, values: Dict[str, object]) -> None:
        """Publish the status and keep it for the 1 Hz repeat."""
        msg = conversions.diagnostics_msg(level, message, values, stamp=self.now(),
                                          name=self.status_name)
        self.last_diagnostics = msg
        self.publish(self.pub_diagnostics, msg)

    def publish_path(self, path: np.ndarray, frame_id: str, stamp_ns: int) -> None:
        """
        Publish the path, stamped with the newest input it answers.

        That is the header stamp of the goal_pose, obstacles or obstacle_cloud message,
        or the node's clock at receipt for a parameter change or ``~/replan``: clients can
        tell what a path answers.
        """
        self.publish(self.pub_path, conversions.path_to_msg(path, frame_id,
                                                            _time_msg(stamp_ns)))

    def publish_plan(self, plan: planning.Plan, frame_id: str) -> None:
        """
        Publish the trajectory and the markers of a plan whose path is published.

        The trajectory starts where the arm is (time 0 = now): the execution has taken
        the plan.
        """
        self.publish_trajectory(plan, frame_id)
        self.publish(self.pub_markers, conversions.planner_markers_msg(
            plan.problem.scene.obstacles, plan.result.path, plan.motion.joints[-1], frame_id,
            self.now()))
        self._node.wake_timers()        # a motion may have started: the stream timer runs

    def publish_trajectory(self, plan: planning.Plan, frame_id: str) -> None:
        """
        Publish ``joint_trajectory`` from the arm's current state (time 0 = now).

        While the arm holds, it is the current frame alone: a trajectory controller that
        executes this topic instead of the setpoints stops with the stream, and never runs
        on into the obstacles that made the guard hold (or past ``~/hold``).
        """
        positions, times = self.store.execution.trajectory()
        if self.store.execution.state == execution.HOLDING:
            positions, times = positions[:1], times[:1] * 0.0
        self.publish(self.pub_trajectory, conversions.joint_trajectory_msg(
            plan.motion.joint_names, positions, times, frame_id))

    def publish_robot_description(self, settings: Dict[str, object]) -> None:
        """Publish the URDF of the arm of ``settings`` when it differs from the last one."""
        text = urdf.robot_description(
            int(settings['num_links']), float(settings['link_length']),
            float(settings['psi_limit_deg']), [float(v) for v in settings['start']],
            float(settings['straight_length']), str(settings['frame_id']))
        if text != self._description:
            self._description = text
            self.publish(self.pub_description, conversions.robot_description_msg(text))

    def publish_setpoint(self, setpoint: execution.Setpoint) -> None:
        """Publish a setpoint of the execution on joint_setpoints and cable_commands."""
        motion, index = setpoint.motion, setpoint.index
        msg = conversions.joint_state_msg(motion.joint_names, motion.positions[index],
                                          self.now())
        self.publish(self.pub_setpoints, msg)
        self.publish(self.pub_joint_states, msg)   # the URDF's joint names
        self.publish(self.pub_cables, conversions.cable_commands_msg(
            setpoint.plan.displacements[index]))


class PlannerShell:
    """
    The node's interface, shared by :class:`PlannerNode` and the managed node.

    A mixin of an rclpy ``Node`` (or ``LifecycleNode``): :meth:`declare_planner` declares
    the parameters and installs the parameter callbacks; :meth:`create_interface` makes the
    input store, the publishers, subscriptions, services, timers and the worker;
    :meth:`start_worker` starts planning; :meth:`destroy_interface` undoes
    :meth:`create_interface`. :class:`PlannerNode` does all of it at construction,
    ``mpemda_ros.node.managed.ManagedPlannerNode`` in its lifecycle transitions.

    Attributes
    ----------
    store : InputStore or None
        The newest inputs and the published plan (None before :meth:`create_interface`).
    pipeline : planning.Pipeline
        What the worker runs for each request.
    worker : Worker or None
        The planning thread (None while not planning).

    """

    store: Optional[InputStore] = None
    worker: Optional[Worker] = None
    _timers_guard: Optional[GuardCondition] = None   # made with the interface

    def declare_planner(self) -> Dict[str, object]:
        """
        Declare the parameters and install the parameter callbacks; return the values.

        A whole number given for a double (``-p n:=2``, a params file's ``n: 2``) is that
        double: at start-up in the overrides before they are declared, later in the pre-set
        callback. rclpy runs no pre-set callback on declarations and keeps the overrides
        (params files, ``-p``, the constructor's ``parameter_overrides``) in
        ``Node._parameter_overrides``, which has no public accessor in Jazzy.
        """
        overrides = self._parameter_overrides
        overrides.update((param.name, param) for param in
                         self._coerce_parameters(list(overrides.values())))
        self.add_pre_set_parameters_callback(self._coerce_parameters)
        self._planner_settings = parameters.declare(self)
        self._pending_change: Optional[parameters.ParameterChange] = None
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        return self._planner_settings

    def make_publisher(self, msg_type: type, topic: str, qos: QoSProfile) -> object:
        """Return a publisher of the interface (the managed node makes lifecycle ones)."""
        return self.create_publisher(msg_type, topic, own_qos(qos),
                                     qos_overriding_options=QOS_OVERRIDES)

    def create_interface(self, settings: Dict[str, object]) -> None:
        """
        Create the store, the publishers, subscriptions, services, timers and the worker.

        Raises ValueError (invalid parameters) or OSError (scene file) with the reason.
        """
        reason = parameters.validate_settings(settings)
        if reason:
            raise ValueError('invalid parameters: %s' % reason)
        base_scene = parameters.load_base_scene(str(settings['scene_file']))
        self.store = InputStore(settings, base_scene,
                                lambda: self.get_clock().now().nanoseconds)
        self._output = _NodeOutput(self, self.store)
        self._output.publish_robot_description(settings)
        self.pipeline = planning.Pipeline(self.store, self._output)
        self._obstacles_seen: collections.deque = collections.deque(maxlen=OBSTACLES_SEEN)
        goal = self.create_subscription(PoseStamped, 'goal_pose', self._on_goal,
                                        own_qos(GOAL_QOS), qos_overriding_options=QOS_OVERRIDES)
        # Two subscriptions (docs/interface.md, obstacles): the volatile one matches every
        # reliable publisher, the transient local one gets a latched publisher's last
        # message when this node starts later; a sample of a transient local publisher
        # reaches both and is applied once. The executor takes the volatile one's first (it
        # is made first); the transient local one's is taken serialized, so that the second
        # copy costs no conversion to Python objects, and by the volatile one's callback
        # when it is there already (_take_latched).
        obstacles = self.create_subscription(MarkerArray, 'obstacles', self._on_obstacles,
                                             own_qos(OBSTACLES_QOS),
                                             qos_overriding_options=QOS_OVERRIDES)
        self._latched_obstacles = self.create_subscription(
            MarkerArray, 'obstacles', self._on_latched_obstacles, own_qos(LATCHED_QOS),
            qos_overriding_options=QOS_OVERRIDES_LATCHED, raw=True)
        cloud = self.create_subscription(PointCloud2, 'obstacle_cloud', self._on_cloud,
                                         own_qos(qos_profile_sensor_data),
                                         qos_overriding_options=QOS_OVERRIDES)
        self._subscriptions_made = [goal, obstacles, self._latched_obstacles, cloud]
        self._services_made = [
            self.create_service(Trigger, '~/replan', self._on_replan),
            self.create_service(Trigger, '~/cancel', self._on_cancel),
            self.create_service(Trigger, '~/hold', self._on_hold),
            self.create_service(Trigger, '~/resume', self._on_resume),
            # Its own callback group: with the multi-threaded executor of main() a plan
            # asked for here runs beside the topic callbacks, never blocking them.
            self.create_service(GetPlan, '~/plan', self._on_plan,
                                callback_group=MutuallyExclusiveCallbackGroup()),
        ]
        self._feedback_subscription = None
        self._feedback_error = ''           # the last reason a feedback message was rejected
        self._subscribe_feedback(str(settings['execution.feedback_topic']))
        self._stream_timer = self.create_timer(1.0 / float(settings['setpoint_rate']),
                                               self._on_stream_timer)
        self._diagnostics_timer = self.create_timer(1.0, self._on_diagnostics_timer)
        self._watchdog_timer = self.create_timer(0.1, self._on_cloud_watchdog)
        # The worker starts motions; timers are the executor's: it wakes the executor here.
        self._timers_guard = self.create_guard_condition(self._update_timers)
        self._update_timers()

    def start_worker(self, kind: str) -> None:
        """Start a worker thread and ask it for a plan (``kind``: why, e.g. 'startup')."""
        self.store.resume()
        self.worker = Worker(self.store, self.pipeline, name='mpemda_planner_worker')
        self.store.request(kind)
        self.worker.start()

    def destroy_interface(self) -> None:
        """Stop the worker and destroy what :meth:`create_interface` made."""
        self.stop()
        self.worker = None
        if self.store is None:
            return
        for timer in (self._stream_timer, self._diagnostics_timer, self._watchdog_timer):
            self.destroy_timer(timer)
        guard, self._timers_guard = self._timers_guard, None
        self.destroy_guard_condition(guard)
        self._subscribe_feedback('')
        for subscription in self._subscriptions_made:
            self.destroy_subscription(subscription)
        for service in self._services_made:
            self.destroy_service(service)
        output = self._output
        for publisher in (output.pub_path, output.pub_trajectory, output.pub_markers,
                          output.pub_setpoints, output.pub_cables, output.pub_diagnostics,
                          output.pub_description, output.pub_joint_states):
            self.drop_publisher(publisher)
        self._planner_settings = self.store.settings
        self.store = None

    def _subscribe_feedback(self, topic: str) -> None:
        """Subscribe to the arm's JointState feedback on ``topic`` ('' = none, open loop)."""
        if self._feedback_subscription is not None:
            self.destroy_subscription(self._feedback_subscription)
            self._feedback_subscription = None
        if topic:
            # Its own callback group: in main()'s two-thread executor the feedback is taken
            # beside a long callback of the default group (a large cloud), not after it.
            self._feedback_subscription = self.create_subscription(
                JointState, topic, self._on_feedback, own_qos(qos_profile_sensor_data),
                qos_overriding_options=QOS_OVERRIDES,
                callback_group=MutuallyExclusiveCallbackGroup())

    def drop_publisher(self, publisher: object) -> None:
        """Destroy a publisher made by :meth:`make_publisher`."""
        self.destroy_publisher(publisher)

    def planning_enabled(self) -> bool:
        """Return whether the node plans (the managed node: only while active)."""
        return self.store is not None

    # ------------------------------------------------------------------ parameters
    def current_settings(self) -> Dict[str, object]:
        """Return the current parameter values of the planner's table."""
        return self.store.settings if self.store is not None else self._planner_settings

    def _coerce_parameters(self, params: List[Parameter]) -> List[Parameter]:
        """Give a whole number for a double parameter as that double (pre-set callback)."""
        coerced = []
        for param in params:
            value = parameters.coerced(param.name, param.value)
            coerced.append(param if value is None else Parameter(param.name, value=value))
        return coerced

    def _check_parameters(self, params: List[Parameter]
                          ) -> SetParametersResult:
        """
        Validate a parameter change (on-set callback): no side effect on the node.

        The validated change (with the scene of a newly set scene_file, loaded to validate
        it) is kept for :meth:`_apply_parameters`, which rclpy calls right after this one
        for the same request when it succeeds (``Node._set_parameters_atomically_common``).
        """
        change, reason, logged = parameters.check_change(
            self.current_settings(), [(param.name, param.value) for param in params])
        if change is None:
            if logged:
                self.get_logger().warning('parameter change refused: %s' % reason)
            return SetParametersResult(successful=False, reason=reason)
        self._pending_change = change
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: List[Parameter]) -> None:
        """Apply the change validated by :meth:`_check_parameters` (post-set callback)."""
        change, self._pending_change = self._pending_change, None
        if change is None or not change.names:
            return  # use_sim_time, qos_overrides.*: nothing of the planner changed
        if self.store is None:
            self._planner_settings = change.settings  # not configured: taken at create_interface
            return
        rate_changed = float(change.settings['setpoint_rate']) != \
            float(self.store.settings['setpoint_rate'])
        topic = str(change.settings['execution.feedback_topic'])
        if topic != str(self.store.settings['execution.feedback_topic']):
            self._subscribe_feedback(topic)
        self.store.apply_parameters(change)
        self._output.publish_robot_description(change.settings)
        if rate_changed:
            self.destroy_timer(self._stream_timer)
            self._stream_timer = self.create_timer(
                1.0 / float(change.settings['setpoint_rate']), self._on_stream_timer)
        self._update_timers()

    def wake_timers(self) -> None:
        """
        Have the executor update its timers soon (any thread: the worker starts motions).

        A worker that finishes a plan after :meth:`destroy_interface` (or after the context
        shut down) finds the guard condition destroyed: the timers are gone too, so there
        is nothing to wake.
        """
        guard = self._timers_guard
        if guard is None:
            return
        try:
            guard.trigger()
        except InvalidHandle:
            pass

    def _update_timers(self) -> None:
        """
        Run the stream timer only while streaming or in a motion, the watchdog only while watching.

        Every executor wake-up holds the GIL for ~0.7 ms (rclpy's Python executor), time
        the worker loses while planning: an idle node wakes once a second, not 31 times.
        Executor thread only (construction, parameter, cloud, service and stream callbacks,
        the watchdog, and the guard condition the worker triggers when it starts a motion).
        """
        streaming, watching = self.store.timers_wanted()
        for timer, wanted in ((self._stream_timer, streaming),
                              (self._watchdog_timer, watching)):
            if wanted and timer.is_canceled():
                timer.reset()
            elif not wanted and not timer.is_canceled():
                timer.cancel()

    # ------------------------------------------------------------------ callbacks
    def _convert(self, what: str, function, *args):
        """Return ``function(*args)``, or None after rejecting the input with the reason."""
        try:
            return function(*args)
        except conversions.ConversionError as error:
            self._output.reject(what, str(error))
        except Exception as error:  # noqa: B902  a conversion bug must not kill the callback
            self._output.reject(what, 'cannot convert: %r' % (error,))
        return None

    def _on_goal(self, msg: PoseStamped) -> None:
        settings = self.store.settings
        converted = self._convert('goal_pose', conversions.goal_from_pose_stamped, msg,
                                  str(settings['frame_id']),
                                  bool(settings['use_goal_orientation']))
        if converted is None:
            return
        goal, direction = converted
        self.store.set_goal(goal, direction, _stamp_ns(msg.header.stamp))

    def _first_copy(self, info: Dict[str, int]) -> bool:
        """
        Return whether an obstacles sample is new, not the copy of one already received.

        The same sample on both obstacles subscriptions has the same source timestamp and
        publication sequence number (rmw message info): the second copy is dropped. An rmw
        without a source timestamp (0) gives no key: nothing is dropped then.
        """
        key = (info.get('source_timestamp'), info.get('publication_sequence_number'))
        if key[0]:
            if key in self._obstacles_seen:
                return False
            self._obstacles_seen.append(key)
        return True

    def _on_latched_obstacles(self, data: bytes, info: Dict[str, int]) -> None:
        # Serialized (raw subscription): converted only when it is not the second copy.
        if self._first_copy(info):
            msg = self._convert('obstacles', deserialize_message, data, MarkerArray)
            if msg is not None:
                self._apply_obstacles(msg)

    def _on_obstacles(self, msg: MarkerArray, info: Dict[str, int]) -> None:
        if self._first_copy(info):
            self._apply_obstacles(msg)
        self._take_latched()

    def _take_latched(self) -> None:
        """
        Take the transient local subscription's waiting sample, if any, and handle it now.

        A latched publisher's sample arrives on both subscriptions together: taken here,
        its second copy does not wake the executor again (each wake-up rebuilds the wait
        set in Python, ~0.4 ms, twice more for its callback: ~1 ms of the GIL while the
        worker starts planning the first copy). A sample that is not a copy (another
        latched publisher's) is applied, in the order of that subscription, as its own
        callback would; the executor's own take then finds nothing.
        """
        subscription = self._latched_obstacles
        try:
            with subscription.handle:
                taken = subscription.handle.take_message(subscription.msg_type, True)
        except InvalidHandle:
            return    # destroyed meanwhile (destroy_interface)
        if taken is not None:
            self._on_latched_obstacles(*taken)

    def _apply_obstacles(self, msg: MarkerArray) -> None:
        """Apply an obstacles message to the marker obstacles and ask for a plan."""
        frame_id = str(self.store.settings['frame_id'])
        current = self.store.markers
        converted = self._convert('obstacles', conversions.apply_marker_array, current, msg,
                                  frame_id)
        if converted is None:
            return
        updated, warnings = converted
        for warning in warnings:
            self._output.reject('obstacles marker', warning)
        unchanged = updated.keys() == current.keys() and all(
            updated[key] is current[key] for key in updated)
        if unchanged:
            return  # e.g. only rejected markers: keep the warning as the last status
        stamp = max((_stamp_ns(m.header.stamp) for m in msg.markers), default=0)
        self.store.set_markers(updated, stamp)

    def _on_cloud(self, msg: PointCloud2) -> None:
        frame_id = str(self.store.settings['frame_id'])
        converted = self._convert('obstacle_cloud', conversions.pointcloud2_to_xyz, msg,
                                  frame_id)
        if converted is None:
            return
        points, dropped = converted
        if len(points) == 0:
            # A sensor dropout must not erase obstacles: keep the previous cloud.
            self._output.reject('obstacle_cloud', 'empty cloud (%d points, %d non-finite); '
                                'the previous cloud is kept' % (msg.width * msg.height,
                                                                dropped))
            return
        if dropped:
            self.get_logger().debug('obstacle_cloud: dropped %d non-finite points' % dropped)
        resumed = self.store.set_cloud(points, _stamp_ns(msg.header.stamp))
        self._update_timers()
        if resumed:
            self.get_logger().info('obstacle_cloud resumed')

    def _on_cloud_watchdog(self) -> None:
        """Report a cloud publisher that stopped: WARN 'cloud stale', the cloud is kept."""
        stale = self.store.check_cloud()
        if stale is None:
            return
        self._update_timers()  # stopped until the next cloud
        age, timeout = stale
        reason = ('no obstacle_cloud for %.1f s (cloud.timeout %g s); the last cloud is kept'
                  % (age, timeout))
        self.get_logger().warning('cloud stale: %s' % reason)
        self._output.report('WARN', 'cloud stale: %s' % reason, input_warning=reason)

    def _on_replan(self, request: Trigger.Request, response: Trigger.Response
                   ) -> Trigger.Response:
        self.store.request('replan')
        response.success = True
        response.message = 'replanning with the newest inputs'
        return response

    def _on_cancel(self, request: Trigger.Request, response: Trigger.Response
                   ) -> Trigger.Response:
        running = self.store.cancel()
        response.success = running
        response.message = 'cancelling the running plan' if running else 'no plan running'
        return response

    def _on_plan(self, request: GetPlan.Request, response: GetPlan.Response
                 ) -> GetPlan.Response:
        """
        Plan to the request's goal without publishing anything (``~/plan``).

        Runs in its own callback group (see :meth:`create_interface`); the published plan,
        the motion and the inputs stay as they are. An empty path answers a request that
        cannot be planned; the reason is logged.
        """
        settings = self.current_settings()
        frame_id = str(settings['frame_id'])
        stamp = self.get_clock().now().to_msg()
        response.plan = Path(header=Header(frame_id=frame_id, stamp=stamp))
        if not self.planning_enabled():
            self.get_logger().warning('~/plan: no path: the node is not active')
            return response
        try:
            goal, direction = conversions.get_plan_request(
                request, frame_id, settings['start'], bool(settings['use_goal_orientation']))
        except conversions.ConversionError as error:
            self.get_logger().warning('~/plan: no path: %s' % error)
            return response
        store = self.store
        path, reason = self.pipeline.query(store.snapshot(), goal, direction,
                                           lambda: store.stopped)
        if path is None:
            self.get_logger().warning('~/plan: no path: %s' % reason)
            return response
        response.plan = conversions.path_to_msg(path, frame_id, stamp)
        return response

    def _on_feedback(self, msg: JointState) -> None:
        try:
            position = conversions.joint_state_position(msg, 'base_feed')
        except conversions.ConversionError as error:
            # Rejected once per reason, not at the feedback's rate; the arm goes stale.
            if str(error) != self._feedback_error:
                self._feedback_error = str(error)
                self._output.reject('execution.feedback_topic', str(error))
            return
        self._feedback_error = ''
        self.store.execution.feedback(position, time.monotonic())

    def _on_hold(self, request: Trigger.Request, response: Trigger.Response
                 ) -> Trigger.Response:
        response.success, response.message = self.store.execution.hold(time.monotonic())
        self._execution_changed()
        return response

    def _on_resume(self, request: Trigger.Request, response: Trigger.Response
                   ) -> Trigger.Response:
        response.success, response.message = self.store.execution.resume(time.monotonic())
        self._execution_changed()
        return response

    def _execution_changed(self) -> None:
        """
        Say what follows a change of the execution's state (executor thread).

        /diagnostics, joint_trajectory again (while the arm holds: its current frame
        alone) and the stream timer (it stops once the motion ended and nothing streams).
        """
        self._output.report_execution()
        plan = self.store.plan
        if plan is not None:
            self._output.publish_trajectory(plan, str(self.store.settings['frame_id']))
        self._update_timers()

    def _on_stream_timer(self) -> None:
        """
        Advance the arm by one setpoint, guarded by the latest scene, and stream it.

        The guard (:meth:`Execution.tick`) runs here, where the obstacles arrive, before
        the setpoint goes out; when it blocks the motion the worker plans a continuation.
        After the end of the motion the final setpoint is held (re-sent).
        """
        if not self.planning_enabled():
            return      # an inactive managed node streams nothing: the arm is not moved
        store = self.store
        arm = store.execution
        scene, serial = self.pipeline.latest_scene()
        setpoint = arm.tick(time.monotonic(), scene, serial)
        if setpoint is not None and bool(store.settings['stream_setpoints']):
            self._output.publish_setpoint(setpoint)
        if arm.changed:
            self._execution_changed()
            if arm.guard_blocked():
                store.request('blocked')

    def _on_diagnostics_timer(self) -> None:
        if self._output.last_diagnostics is not None:
            # Rebuilt: the execution values (the feed) move between two plans.
            self._output.report_execution()

    # ------------------------------------------------------------------ worker
    def stop(self, timeout: float = 0.5) -> None:
        """Stop the worker (cancels a running plan) and wait up to ``timeout`` seconds."""
        if self.worker is not None:
            self.worker.stop(timeout)

    def worker_alive(self) -> bool:
        """Return whether the worker thread still runs."""
        return self.worker is not None and self.worker.alive()


class PlannerNode(PlannerShell, Node):
    """
    The rclpy node ``mpemda_planner``: plans from its construction to its destruction.

    See :class:`PlannerShell` for its attributes.
    """

    def __init__(self, **kwargs) -> None:
        Node.__init__(self, NODE_NAME, **kwargs)
        self.create_interface(self.declare_planner())
        self.start_worker('startup')


class PlannerExecutor(MultiThreadedExecutor):
    """
    rclpy's MultiThreadedExecutor whose loop waits for a callback to start in its thread.

    rclpy's loop (Jazzy, rclpy 7.1, ``Executor._wait_for_ready_callbacks``) yields a
    callback handed to the pool but not yet started again at every turn, and the base
    class hands it to the pool again: the spinning thread turns without blocking and keeps
    the GIL, which the pool thread that should run the callback gets only after the
    interpreter's switch interval (5 ms). Measured on an obstacles message: 1-6 ms from
    its arrival to its callback. Here each callback goes to the pool once, and the spinning
    thread waits (releasing the GIL) until it started, at most ``start_wait`` seconds (all
    threads of the pool busy: the loop still turns, for a signal or the shutdown).
    Otherwise as the base class: the callback groups, the threads and the exceptions that
    a callback raises (re-raised by the spin call that finds it done).
    """

    def __init__(self, num_threads: int, start_wait: float, **kwargs) -> None:
        super().__init__(num_threads, **kwargs)
        self.start_wait = start_wait
        self._started: Dict[object, threading.Event] = {}   # per handed-over callback

    def _spin_once_impl(self, timeout_sec: Optional[float] = None,
                        wait_condition=lambda: False) -> None:
        try:
            handler, _, _ = self.wait_for_ready_callbacks(timeout_sec, None, wait_condition)
        except (ExternalShutdownException, ShutdownException, TimeoutException,
                ConditionReachedException):
            return
        started = self._started.get(handler)
        if started is None:
            self._futures.append(handler)
        if started is None or (started.is_set() and not handler.executing()):
            # New, or a coroutine callback that awaits (yielded again to be resumed).
            started = self._started[handler] = threading.Event()
            self.submit(handler, started)
        started.wait(self.start_wait)
        for future in self._futures[:]:
            if future.done():
                self._futures.remove(future)
                del self._started[future]
                future.result()  # raise any exception of the callback

    def submit(self, handler: object, started: threading.Event) -> None:
        """Hand ``handler`` (an rclpy Task) to the pool; ``started`` is set as it starts."""
        self._executor.submit(_run_started, handler, started)


def _run_started(handler, started: threading.Event) -> None:
    started.set()
    handler()


#: Signals that stop the node; set by :func:`_on_stop_signal` (main thread only).
_STOP_SIGNALS: List[int] = []
#: Longest wait for the worker at exit (s); a plan that does not notice the stop flag
#: within it (a long non-cancellable evaluation) is abandoned, see :func:`main`.
WORKER_JOIN_TIMEOUT = 0.3
#: Longest sleep of the main loop in ``spin_once`` (s): bounds the reaction to a signal.
SPIN_PERIOD = 0.05


def _on_stop_signal(signum: int, frame: object) -> None:
    """Record SIGINT/SIGTERM; the main loop of :func:`main` then stops in order."""
    _STOP_SIGNALS.append(signum)


def wants_help(argv: Sequence[str]) -> bool:
    """Return whether the command line before ``--ros-args`` asks for ``-h``/``--help``."""
    argv = list(argv)
    if '--ros-args' in argv:
        argv = argv[:argv.index('--ros-args')]
    return '-h' in argv or '--help' in argv


def main(args: Optional[List[str]] = None, exit_process: bool = True,
         node_class: type = PlannerNode, program: str = 'planner') -> int:
    """
    Run the node until Ctrl-C or SIGTERM; exit with code 0 on a clean stop, 1 on bad input.

    ``node_class`` is :class:`PlannerNode` (executable ``planner``) or the managed node
    (``managed_planner``, :mod:`mpemda_ros.node.managed`). ``-h``/``--help`` prints the
    parameter table and exits 0 without starting ROS.

    Shutdown is done in this (main) thread, in order: the worker is stopped, the executor
    shut down, the node destroyed and rclpy shut down; then the process ends with
    ``os._exit`` after flushing its output (``exit_process``; False returns the exit code
    instead, for embedding). Each step that departs from the usual ``rclpy.spin`` works
    around an upstream behaviour, described where it is done.
    """
    if wants_help(sys.argv[1:] if args is None else args):
        sys.stdout.write(parameters.help_text(program))
        sys.stdout.flush()
        return 0
    # Signals. rclpy.init installs SIGINT/SIGTERM handlers that only wake a helper thread,
    # which then shuts down every initialized context (ros2/rclpy pull request 844, "Shutdown
    # asynchronously when sigint is received"; the mechanism is described in pull request
    # 1331): the context goes away while the executor waits on it or a callback or the
    # worker publishes. Such a teardown from another thread races the executor's use of
    # its wait set and guard conditions (one race of the kind, between Executor.shutdown's
    # cleanup and a wait in progress, is ros2/rclpy issue 968); on Jazzy it occasionally
    # crashed this process with SIGSEGV. So rclpy installs no handlers
    # (SignalHandlerOptions.NO); Python handlers only record the signal, and the spin loop
    # below notices it within SPIN_PERIOD and shuts down in this thread.
    del _STOP_SIGNALS[:]
    previous = {signum: signal.signal(signum, _on_stop_signal)
                for signum in (signal.SIGINT, signal.SIGTERM)}
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    # Two threads: the node's callbacks share its default (mutually exclusive) callback
    # group, so they still run one at a time; ``~/plan`` has its own group and plans in
    # the second thread without blocking them.
    executor = PlannerExecutor(num_threads=2, start_wait=SPIN_PERIOD)
    code = 0
    thresholds = gc.get_threshold()
    try:
        node = node_class()
        executor.add_node(node)
        # Garbage collection (see mpemda_ros.node.worker): everything made so far
        # (modules, message classes, the node) lives as long as the process, so it is
        # moved out of the collector's reach (gc.freeze, python/cpython issue 75739). Else
        # a full collection scans those ~65 000 objects every few updates, a 25-75 ms pause
        # of the worker (measured: p95 of the GC time per update 26-32 ms, after freezing
        # 0.7 ms). No automatic full collections: the worker runs them when idle.
        gc.collect()
        gc.freeze()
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
        # Executor.shutdown is bounded: it would wait for callbacks still running with no
        # timeout; a ``~/plan`` still planning in the pool thread stops at its next step
        # (its cancel callback sees the stopped store), and rclpy 7.1 (Jazzy) marks the
        # executor shut down before it checks whether to wait, so it does not wait at
        # all. The bound keeps the exit within a second on versions that do wait.
        executor.shutdown(timeout_sec=0.2)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    # Exit. Everything is shut down; finalizing the interpreter would now run a last full
    # collection and the static destructors of the DDS library (Fast DDS releases its
    # participant factory and transports in them; what still refers to those at that point
    # fails, ros2/rmw_fastrtps issue 761): 0.3-1 s on a loaded machine. It would also run
    # beside an abandoned worker still inside a non-cancellable computation, and a daemon
    # thread that wakes during finalization can crash the process (python/cpython issue
    # 84058). So the process ends here, after flushing its output.
    sys.stdout.flush()
    sys.stderr.flush()
    if exit_process:
        os._exit(code)
    return code
