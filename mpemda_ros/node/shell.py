"""
The rclpy shell of the node: parameters, topics, services, timers, threads and main().

Everything that decides is plain Python in the other modules of this package; this module
wires it to rclpy. Subscription, service and parameter callbacks run in the executor
thread and only convert messages (:mod:`mpemda_ros.conversions`), store the newest inputs
(:class:`~mpemda_ros.node.inputs.InputStore`) and wake the worker
(:class:`~mpemda_ros.node.worker.Worker`); they never plan. Setpoints are streamed by an
executor timer from arrays the worker prepared (:class:`~mpemda_ros.node.planning.Plan`).

Parameters: the on-set callback (:meth:`PlannerNode._check_parameters`) only validates;
the post-set callback (:meth:`PlannerNode._apply_parameters`) applies the change (base
scene, goal, timers) and asks for a new plan.
"""

import gc
import os
import signal
import sys
import time
from typing import Dict, List, Optional

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from mpemda_ros import conversions
from mpemda_ros.node import parameters, planning
from mpemda_ros.node.inputs import InputStore
from mpemda_ros.node.parameters import NODE_NAME
from mpemda_ros.node.worker import GC_NO_AUTOMATIC_FULL, Worker
from nav_msgs.msg import Path
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data, QoSProfile,
                       ReliabilityPolicy)
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64MultiArray, Header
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


def _stamp_ns(stamp: Time) -> int:
    """Return a builtin_interfaces/Time as integer nanoseconds (0 for an unset stamp)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _time_msg(nanoseconds: int) -> Time:
    """Return the builtin_interfaces/Time of integer nanoseconds."""
    return Time(sec=int(nanoseconds // 1_000_000_000),
                nanosec=int(nanoseconds % 1_000_000_000))


class _NodeOutput(planning.Output):
    """The pipeline's output as messages on the node's publishers and lines in its log."""

    def __init__(self, node: 'PlannerNode', store: InputStore) -> None:
        super().__init__(store)
        self._node = node
        self._logger = node.get_logger()
        self.last_diagnostics: Optional[DiagnosticArray] = None
        self.pub_path = node.create_publisher(Path, 'planned_path', LATCHED_QOS)
        self.pub_trajectory = node.create_publisher(JointTrajectory, 'joint_trajectory',
                                                    LATCHED_QOS)
        self.pub_markers = node.create_publisher(MarkerArray, 'planner_markers', LATCHED_QOS)
        self.pub_setpoints = node.create_publisher(JointState, 'joint_setpoints', STREAM_QOS)
        self.pub_cables = node.create_publisher(Float64MultiArray, 'cable_commands',
                                                STREAM_QOS)
        self.pub_diagnostics = node.create_publisher(DiagnosticArray, '/diagnostics', 10)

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
        msg = conversions.diagnostics_msg(level, message, values, stamp=self.now())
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
        """Publish the trajectory and the markers of a plan whose path is published."""
        self.publish(self.pub_trajectory, conversions.joint_trajectory_msg(
            plan.motion.joint_names, plan.motion.positions, plan.times, frame_id))
        self.publish(self.pub_markers, conversions.planner_markers_msg(
            plan.problem.scene.obstacles, plan.result.path, plan.motion.joints[-1], frame_id,
            self.now()))

    def publish_setpoint(self, plan: planning.Plan, index: int) -> None:
        """Publish frame ``index`` of a plan's motion on joint_setpoints and cable_commands."""
        self.publish(self.pub_setpoints, conversions.joint_state_msg(
            plan.motion.joint_names, plan.motion.positions[index], self.now()))
        self.publish(self.pub_cables, conversions.cable_commands_msg(plan.displacements[index]))


class PlannerNode(Node):
    """
    The rclpy node ``mpemda_planner``: parameters, topics, services and the worker.

    Attributes
    ----------
    store : InputStore
        The newest inputs and the published plan.
    pipeline : planning.Pipeline
        What the worker runs for each request.
    worker : Worker
        The planning thread.

    """

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        settings = parameters.declare(self)
        reason = parameters.validate_settings(settings)
        if reason:
            raise ValueError('invalid parameters: %s' % reason)
        base_scene = parameters.load_base_scene(str(settings['scene_file']))
        self.store = InputStore(settings, base_scene,
                                lambda: self.get_clock().now().nanoseconds)
        self._output = _NodeOutput(self, self.store)
        self.pipeline = planning.Pipeline(self.store, self._output)
        self._pending_change: Optional[parameters.ParameterChange] = None

        self.create_subscription(PoseStamped, 'goal_pose', self._on_goal, GOAL_QOS)
        self.create_subscription(MarkerArray, 'obstacles', self._on_obstacles, LATCHED_QOS)
        self.create_subscription(PointCloud2, 'obstacle_cloud', self._on_cloud,
                                 qos_profile_sensor_data)
        self.create_service(Trigger, '~/replan', self._on_replan)
        self.create_service(Trigger, '~/cancel', self._on_cancel)
        self._stream_timer = self.create_timer(1.0 / float(settings['setpoint_rate']),
                                               self._on_stream_timer)
        self.create_timer(1.0, self._on_diagnostics_timer)
        self._watchdog_timer = self.create_timer(0.1, self._on_cloud_watchdog)
        self._update_timers()
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self.worker = Worker(self.store, self.pipeline, name='mpemda_planner_worker')
        self.store.request('startup')
        self.worker.start()

    # ------------------------------------------------------------------ parameters
    def _check_parameters(self, params: List[Parameter]
                          ) -> SetParametersResult:
        """
        Validate a parameter change (on-set callback): no side effect on the node.

        The validated change (with the scene of a newly set scene_file, loaded to validate
        it) is kept for :meth:`_apply_parameters`, which rclpy calls right after this one
        for the same request when it succeeds (``Node._set_parameters_atomically_common``).
        """
        change, reason, logged = parameters.check_change(
            self.store.settings, [(param.name, param.value) for param in params])
        if change is None:
            if logged:
                self.get_logger().warning('parameter change refused: %s' % reason)
            return SetParametersResult(successful=False, reason=reason)
        self._pending_change = change
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: List[Parameter]) -> None:
        """Apply the change validated by :meth:`_check_parameters` (post-set callback)."""
        change, self._pending_change = self._pending_change, None
        rate_changed = float(change.settings['setpoint_rate']) != \
            float(self.store.settings['setpoint_rate'])
        self.store.apply_parameters(change)
        if rate_changed:
            self.destroy_timer(self._stream_timer)
            self._stream_timer = self.create_timer(
                1.0 / float(change.settings['setpoint_rate']), self._on_stream_timer)
        self._update_timers()

    def _update_timers(self) -> None:
        """
        Run the stream timer only while streaming, the cloud watchdog only while watching.

        Every executor wake-up holds the GIL for ~0.7 ms (rclpy's Python executor), time
        the worker loses while planning: an idle node wakes once a second, not 31 times.
        Executor thread only (construction, parameter and cloud callbacks, the watchdog).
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

    def _on_obstacles(self, msg: MarkerArray) -> None:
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

    def _on_stream_timer(self) -> None:
        plan, start, streaming = self.store.stream_state()
        if plan is None or not streaming:
            return
        # Hold the final setpoint after the end of the motion.
        index = planning.setpoint_index(plan.times, time.monotonic() - start)
        self._output.publish_setpoint(plan, index)

    def _on_diagnostics_timer(self) -> None:
        last = self._output.last_diagnostics
        if last is not None:
            # A fresh message: the worker may be publishing ``last`` right now.
            self._output.publish(self._output.pub_diagnostics, DiagnosticArray(
                header=Header(stamp=self._output.now()), status=last.status))

    # ------------------------------------------------------------------ worker
    def stop(self, timeout: float = 0.5) -> None:
        """Stop the worker (cancels a running plan) and wait up to ``timeout`` seconds."""
        self.worker.stop(timeout)

    def worker_alive(self) -> bool:
        """Return whether the worker thread still runs."""
        return self.worker.alive()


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


def main(args: Optional[List[str]] = None, exit_process: bool = True) -> int:
    """
    Run the node until Ctrl-C or SIGTERM; exit with code 0 on a clean stop, 1 on bad input.

    Shutdown is done in this (main) thread, in order: the worker is stopped, the executor
    shut down, the node destroyed and rclpy shut down; then the process ends with
    ``os._exit`` after flushing its output (``exit_process``; False returns the exit code
    instead, for embedding). Each step that departs from the usual ``rclpy.spin`` works
    around an upstream behaviour, described where it is done.
    """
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
    executor = SingleThreadedExecutor()
    code = 0
    thresholds = gc.get_threshold()
    try:
        node = PlannerNode()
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
        # timeout; here none runs (spin_once returned in this thread), and rclpy 7.1
        # (Jazzy) marks the executor shut down before it checks whether to wait, so it
        # does not wait at all. The bound keeps the exit within a second on versions that
        # do wait.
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
