"""
The newest inputs of the node and the preemption rule (plain Python, no rclpy).

:class:`InputStore` holds what the callbacks accepted (parameters, goal, marker obstacles,
the last cloud, the base scene) and what the worker needs to know about it: every accepted
input gets the next sequence number (``version``); the changes that cancel a running plan
also bump ``preempt``. A plan started with a :class:`Snapshot` is stale as soon as the
store's ``preempt`` differs from the snapshot's (:meth:`InputStore.stale`, the planner's
cancel callback), and a plan that finished while obstacles changed is checked against the
newest ones (:meth:`InputStore.changed_since`).

Threads: the executor thread writes through the methods here, all under :attr:`lock`;
the worker takes snapshots under it and reads a few fields without it where a torn read is
harmless (documented per method).
"""

import dataclasses
import threading
import time
from typing import Callable, Dict, FrozenSet, Optional, Set, Tuple, Union

from mpemda_ros import scene as scene_mod
from mpemda_ros.node import parameters
from mpemda_ros.node.execution import Execution
from mpemda_ros.node.parameters import ParameterChange
import numpy as np

#: What :meth:`InputStore.next_request` returns when the worker stayed idle for its timeout.
IDLE = 'idle'
#: Requests that follow a scene change: they do not preempt a plan started for one.
SCENE_KINDS = frozenset(('obstacles', 'blocked'))


@dataclasses.dataclass
class Snapshot:
    """
    The inputs a plan starts from (a consistent copy, taken under the store's lock).

    Attributes
    ----------
    version, preempt : int
        The store's input sequence number and preemption counter at the snapshot.
    input_stamp_ns : int
        Stamp of the newest input (its header stamp, or the node clock at receipt).
    goal_stamp_ns : int
        Stamp of the goal (goal_pose header, or the node clock for the goal parameter).
    planning_started_ns : int
        Node clock when the snapshot was taken.
    received, woken : float
        ``time.perf_counter()`` when the newest input was accepted and at the snapshot.
    settings : dict
        The parameter values.
    base_scene : Scene
        The scene file's scene.
    goal : ndarray, shape (3,)
    goal_direction : ndarray, shape (3,), or None
    markers : tuple
        The obstacles from ``obstacles`` markers.
    cloud : ndarray, shape (P, 3), or None
        The last obstacle_cloud.

    """

    version: int
    preempt: int
    input_stamp_ns: int
    goal_stamp_ns: int
    planning_started_ns: int
    received: float
    woken: float
    settings: Dict[str, object]
    base_scene: scene_mod.Scene
    goal: np.ndarray
    goal_direction: Optional[np.ndarray]
    markers: tuple
    cloud: Optional[np.ndarray]


class InputStore:
    """
    The node's newest inputs, their sequence numbers and the worker's wake-up.

    Parameters
    ----------
    settings : dict
        The validated parameter values.
    base_scene : Scene
        The scene of ``settings['scene_file']``.
    clock_ns : callable
        Returns the node clock in integer nanoseconds (stamps of inputs without one).

    """

    def __init__(self, settings: Dict[str, object], base_scene: scene_mod.Scene,
                 clock_ns: Callable[[], int]) -> None:
        self.lock = threading.Lock()
        self._wake = threading.Condition(self.lock)
        self._clock_ns = clock_ns
        self._settings = settings
        self._base_scene = base_scene
        self._goal = np.array(settings['goal'], dtype=float)
        self._goal_direction: Optional[np.ndarray] = None
        self._accepted_goal = (self._goal.copy(), None)
        self._markers: Dict[object, object] = {}
        self._cloud_points: Optional[np.ndarray] = None
        self._version = 0              # bumped by every input change (input sequence number)
        self._preempt_version = 0      # bumped by the changes that cancel a running plan
        self._input_stamp_ns = clock_ns()  # of the newest input
        self._input_received = time.perf_counter()  # when the newest input was accepted
        self._goal_stamp_ns = self._input_stamp_ns  # of the goal (goal_pose or parameter)
        self._accepted_goal_stamp_ns = self._goal_stamp_ns
        self._cloud_received: Optional[float] = None  # monotonic time of the last cloud
        self._cloud_stale = False
        self._scene_warning = ''       # why the last scene_file reload failed, if it did
        self._kinds: Set[str] = set()  # what changed since the worker last looked
        self._cancel_requested = False
        self._planning = False
        self._running_kinds: FrozenSet[str] = frozenset()   # what the running plan answers
        self._stop = False
        self._plan: Optional[object] = None     # the published plan (planning.Plan)
        #: Where the arm is and what it does (its own lock: the stream ticks it).
        self.execution = Execution(parameters.execution_config(settings))

    # ------------------------------------------------------------------ reads
    # Attribute reads are atomic: these return references to values that are replaced,
    # never modified in place, so they need no lock.
    @property
    def settings(self) -> Dict[str, object]:
        """Return the current parameter values (replaced as a whole on every change)."""
        return self._settings

    @property
    def markers(self) -> Dict[object, object]:
        """Return the marker obstacles by (ns, id) (replaced as a whole on every change)."""
        return self._markers

    @property
    def base_scene(self) -> scene_mod.Scene:
        """Return the scene of scene_file (replaced as a whole on every change)."""
        return self._base_scene

    @property
    def cloud(self) -> Optional[np.ndarray]:
        """Return the last accepted obstacle_cloud points, or None."""
        return self._cloud_points

    @property
    def goal(self) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """Return the goal and its approach direction (copies)."""
        with self.lock:
            return self._goal.copy(), (None if self._goal_direction is None
                                       else self._goal_direction.copy())

    @property
    def version(self) -> int:
        """Return the input sequence number of the newest accepted input."""
        return self._version

    @property
    def plan(self) -> Optional[object]:
        """Return the published planning.Plan, or None (written by the worker only)."""
        return self._plan

    @property
    def cloud_stale(self) -> bool:
        """Whether the cloud publisher stopped (see :meth:`check_cloud`)."""
        return self._cloud_stale

    @property
    def scene_warning(self) -> str:
        """Why the last scene_file reload failed ('' when it did not)."""
        return self._scene_warning

    @property
    def stopped(self) -> bool:
        """Whether :meth:`stop` was called."""
        return self._stop

    @property
    def cancel_requested(self) -> bool:
        """Whether ``~/cancel`` asked to stop the running plan."""
        return self._cancel_requested

    def idle(self) -> bool:
        """Return whether the worker has nothing running and nothing pending."""
        with self.lock:
            return not self._planning and not self._kinds

    # ------------------------------------------------------------------ inputs
    def _request_locked(self, kind: str, stamp_ns: int = 0) -> None:
        # Every accepted input gets the next sequence number; goals, parameters and
        # ~/replan preempt a running plan. An obstacle update preempts only a plan that was
        # not itself started for obstacles: the restarted plan then covers obstacle changes,
        # so at sensor rates (50 Hz) plans are preempted once at most instead of never
        # finishing; a result is checked against the newest obstacles before it is published.
        # The stream guard's request for a continuation ('blocked') follows obstacles.
        self._version += 1
        if kind not in SCENE_KINDS or (self._planning and
                                       not SCENE_KINDS & self._running_kinds):
            self._preempt_version += 1
        self._input_stamp_ns = stamp_ns or self._clock_ns()
        self._input_received = time.perf_counter()
        self._kinds.add(kind)
        self._wake.notify_all()

    def request(self, kind: str) -> None:
        """
        Ask the worker to plan with the newest inputs (``'replan'``, ``'startup'``).

        ``'blocked'``: the stream guard holds the arm; plan a continuation.
        """
        with self.lock:
            self._request_locked(kind)

    def set_goal(self, goal: np.ndarray, direction: Optional[np.ndarray],
                 stamp_ns: int) -> None:
        """Accept a goal_pose (``stamp_ns`` its header stamp; 0: the clock now)."""
        with self.lock:
            self._goal, self._goal_direction = goal, direction
            self._goal_stamp_ns = stamp_ns or self._clock_ns()
            self._request_locked('goal', self._goal_stamp_ns)

    def set_markers(self, markers: Dict[object, object], stamp_ns: int) -> None:
        """Accept the marker obstacles after an ``obstacles`` message."""
        with self.lock:
            self._markers = markers
            self._request_locked('obstacles', stamp_ns)

    def set_cloud(self, points: np.ndarray, stamp_ns: int) -> bool:
        """Accept an obstacle_cloud; return whether it ends a stale period."""
        with self.lock:
            self._cloud_points = points
            self._cloud_received = time.monotonic()
            resumed, self._cloud_stale = self._cloud_stale, False
            self._request_locked('obstacles', stamp_ns)
        return resumed

    def forget_cloud(self) -> None:
        """Drop the cloud without replanning (no message clears one: empty ones are refused)."""
        with self.lock:
            self._cloud_points = None

    def apply_parameters(self, change: ParameterChange) -> None:
        """Apply a validated parameter change and ask for a plan with it."""
        with self.lock:
            if change.base_scene is not None:
                self._base_scene = change.base_scene
                self._scene_warning = ''
            if 'goal' in change.names:  # even when unchanged
                self._goal = np.array(change.settings['goal'], dtype=float)
                self._goal_direction = None
                self._goal_stamp_ns = self._clock_ns()
            self._settings = change.settings
            self.execution.configure(parameters.execution_config(change.settings),
                                     time.monotonic())
            self._request_locked('params')

    def cancel(self) -> bool:
        """Ask the running plan to stop (``~/cancel``); return whether one was running."""
        with self.lock:
            running = self._planning
            if running:
                self._cancel_requested = True
        return running

    def timers_wanted(self) -> Tuple[bool, bool]:
        """Return (run the stream timer, watch the cloud): which timers should run."""
        # Read before the store's lock: the execution has its own.
        moving = self.execution.active()
        with self.lock:
            # The stream timer also runs the guard and follows the feedback: it runs while
            # the arm is in a motion even when no setpoint is streamed, so that the guard
            # holds joint_trajectory for a controller that executes it instead.
            streaming = bool(self._settings['stream_setpoints']) or \
                bool(self._settings['execution.feedback_topic']) or moving
            watching = float(self._settings['cloud.timeout']) > 0.0 and \
                self._cloud_received is not None and not self._cloud_stale
        return streaming, watching

    def check_cloud(self) -> Optional[Tuple[float, float]]:
        """
        Mark the cloud stale when none came for ``cloud.timeout``.

        Returns (age, timeout) when it just became stale, else None.
        """
        with self.lock:
            timeout = float(self._settings['cloud.timeout'])
            received = self._cloud_received
            if timeout <= 0.0 or received is None or self._cloud_stale:
                return None
            age = time.monotonic() - received
            if age <= timeout:
                return None
            self._cloud_stale = True
        return age, timeout

    def stop(self) -> None:
        """Stop the worker: the running plan is stale, the wait ends."""
        with self.lock:
            self._stop = True
            self._wake.notify_all()

    def resume(self) -> None:
        """
        Undo :meth:`stop` before a new worker starts (a managed node activated again).

        The inputs that arrived meanwhile stay pending: the new worker plans them.
        """
        with self.lock:
            self._stop = False

    # ------------------------------------------------------------------ worker side
    def snapshot(self) -> Snapshot:
        """Return a consistent copy of the inputs (takes the lock)."""
        with self.lock:
            return self._snapshot_locked()

    def _snapshot_locked(self) -> Snapshot:
        return Snapshot(
            version=self._version, preempt=self._preempt_version,
            input_stamp_ns=self._input_stamp_ns, goal_stamp_ns=self._goal_stamp_ns,
            planning_started_ns=self._clock_ns(), received=self._input_received,
            woken=time.perf_counter(), settings=dict(self._settings),
            base_scene=self._base_scene, goal=self._goal.copy(),
            goal_direction=None if self._goal_direction is None
            else self._goal_direction.copy(),
            markers=tuple(self._markers.values()), cloud=self._cloud_points)

    def next_request(self, idle_timeout: Optional[float]
                     ) -> Union[None, str, Tuple[Set[str], Snapshot]]:
        """
        Wait for inputs; return (what changed, snapshot), :data:`IDLE` or None on stop.

        With ``idle_timeout`` (s), :data:`IDLE` is returned when no input came for that
        long. A returned request marks the worker as planning, until :meth:`finish`.
        """
        with self._wake:
            while not self._stop and not self._kinds:
                if idle_timeout is None:
                    self._wake.wait()
                elif not self._wake.wait(idle_timeout) and not self._kinds:
                    break
            if self._stop:
                return None
            if not self._kinds:
                return IDLE
            kinds, self._kinds = self._kinds, set()
            self._running_kinds = frozenset(kinds)
            snap = self._snapshot_locked()
            self._cancel_requested = False
            self._planning = True
            return kinds, snap

    def finish(self) -> None:
        """Mark the running request as done (worker)."""
        with self.lock:
            self._planning = False

    def requeue(self, kinds: Set[str]) -> None:
        """Plan ``kinds`` again with the newest inputs (a dropped, stale attempt)."""
        with self.lock:
            self._kinds |= kinds
            self._wake.notify_all()

    def stale(self, preempt: int) -> bool:
        """
        Return whether a plan started at preemption counter ``preempt`` should stop.

        Read without the lock: planners call this at every step; a torn read is harmless.
        """
        return self._stop or self._cancel_requested or self._preempt_version != preempt

    def preempted(self, preempt: int) -> bool:
        """Return whether a goal, parameter or replan came after ``preempt`` (no lock)."""
        return self._preempt_version != preempt

    def changed_since(self, version: int) -> bool:
        """Return whether any input came after ``version`` (no lock)."""
        return self._version != version

    def restore_goal(self, version: int) -> None:
        """
        Forget a goal that cannot be planned to, unless a newer input arrived meanwhile.

        So that later obstacle updates do not retry it: the goal of the published plan is
        restored.
        """
        with self.lock:
            if self._version == version:
                self._goal = self._accepted_goal[0].copy()
                self._goal_direction = self._accepted_goal[1]
                self._goal_stamp_ns = self._accepted_goal_stamp_ns

    def accept_plan(self, plan: object, goal: np.ndarray, direction: Optional[np.ndarray],
                    goal_stamp_ns: int) -> None:
        """Make ``plan`` (planned to ``goal``) the published one (the execution streams it)."""
        with self.lock:
            self._plan = plan
            self._accepted_goal = (np.asarray(goal, float).copy(), direction)
            self._accepted_goal_stamp_ns = goal_stamp_ns

    def scene_reloaded(self, name: str, base_scene: scene_mod.Scene) -> None:
        """Keep the reloaded scene of ``name`` unless scene_file changed meanwhile."""
        with self.lock:
            if str(self._settings['scene_file']) == name:
                self._base_scene = base_scene
                self._scene_warning = ''

    def scene_failed(self, reason: str) -> None:
        """Record why the reload of scene_file failed (reported with every status)."""
        with self.lock:
            self._scene_warning = reason
