"""
From the inputs to what the node publishes: plain code, testable without DDS.

:class:`Pipeline` turns one request of the worker (what changed, an input
:class:`~mpemda_ros.node.inputs.Snapshot`) into its outcome: the validity check of the
published plan (``replan_policy: on_invalid``), the goal check, the plan
(:func:`mpemda_ros.node.core.plan`), its follow-the-leader motion, the invariant check
(:mod:`mpemda_ros.invariants`), the late-obstacle check, then the path, the cable
displacements and the :class:`Plan` that the trajectory, the markers and the setpoint
stream are made of, and the diagnostics values. It hands them to an :class:`Output`: the
node's publishers and logger (``shell.py`` builds the messages with
:mod:`mpemda_ros.conversions`), or a recorder in the tests.

Order: the path goes out first, as soon as the plan and its motion pass the invariant
check (the replanning latency is measured to it); the body clearance, the cables, the
trajectory and the markers follow, then the status.
"""

import dataclasses
import math
import time
from typing import Callable, Dict, List, Optional, Set, Tuple

from mpemda_ros import cables, evaluation, follow, invariants, sweep
from mpemda_ros import scene as scene_mod
from mpemda_ros.node import core, execution, parameters
from mpemda_ros.node.inputs import InputStore, Snapshot
from mpemda_ros.problem import PlanningProblem, PlanResult, PlanStatus
import numpy as np

#: Feed step of the published motion (metres of platform travel between two points).
FEED_STEP = 0.02
#: At most this many motion frames enter the whole-body clearance check of on_invalid.
BODY_CHECK_FRAMES = 120
#: A goal at least this far from every obstacle and wall (scene.distance) is not inside
#: one; nearer goals are checked obstacle by obstacle (m).
GOAL_FREE_DISTANCE = 1e-9


@dataclasses.dataclass
class Plan:
    """A published (good) plan and what streaming and the validity check need."""

    result: PlanResult
    problem: PlanningProblem
    motion: follow.Motion
    displacements: np.ndarray      # (F, N, C)
    times: np.ndarray              # (F,)
    body_clearance: float          # on the BODY_CHECK_FRAMES subsample
    input_seq: int = 0             # input sequence number (version) planned with
    input_stamp_ns: int = 0        # stamp of the newest input planned with
    goal_stamp_ns: int = 0         # stamp of the goal planned to
    planning_started_ns: int = 0   # node clock when the worker took its input snapshot
    motion_clearance: float = math.inf  # over every frame (the stream guard's bound)


def body_clearance(scene: scene_mod.Scene, motion: follow.Motion, feed: float = 0.0
                   ) -> float:
    """
    Return the whole-body clearance of ``motion`` on at most BODY_CHECK_FRAMES frames.

    From the frame at ``feed`` on: what the arm has done is behind it.
    """
    joints = np.asarray(motion.joints)[execution.frame_index(motion.feeds, feed):]
    step = max(1, int(math.ceil(len(joints) / BODY_CHECK_FRAMES)))
    frames = np.concatenate([joints[::step], joints[-1:]])
    return float(follow.body_clearance(scene, frames))


def violation(plan: Plan, scene: scene_mod.Scene, clearance: float, feed: float = 0.0
              ) -> Optional[str]:
    """
    Return why ``plan`` violates ``clearance`` in ``scene`` (path, then arm), or None.

    Only what lies ahead of the arm at ``feed`` counts: the path from the tip on and the
    body from the frame at ``feed`` on.
    """
    path = plan.result.path
    if feed > 0.0:
        path = execution.path_from(path, execution.tip_arc(plan.motion, feed))
    d_path = evaluation.path_min_distance(scene, path)
    if d_path < clearance - 1e-9:
        return 'new obstacles: path clearance %.3f < %.3f' % (d_path, clearance)
    d_body = body_clearance(scene, plan.motion, feed)
    limit = execution.clearance_limit(clearance, plan.body_clearance)
    if d_body < limit:
        return 'new obstacles: arm clearance %.3f < %.3f' % (
            d_body, limit + execution.LIMIT_TOLERANCE)
    return None


def goal_problem(scene: scene_mod.Scene, goal: np.ndarray) -> Optional[str]:
    """Return why the goal cannot be planned to (inside an obstacle or a wall), or None."""
    if float(scene.distance(goal.reshape(1, 3))[0]) > GOAL_FREE_DISTANCE:
        return None  # clear of everything: one stacked evaluation, no names needed
    distances = scene.distances_by_obstacle(goal.reshape(1, 3))[0]
    names = execution.obstacle_names(scene)
    inside = [names[i] for i in np.flatnonzero(distances <= 0.0)]
    if not inside:
        return None
    walls = set(names[len(scene.obstacles):])
    where = 'outside the walls' if inside[0] in walls else 'inside an obstacle'
    return 'goal %s is %s (%s)' % (np.round(goal, 4).tolist(), where, ', '.join(inside))


def make_problem(scene: scene_mod.Scene, settings: Dict[str, object], goal: np.ndarray,
                 goal_direction: Optional[np.ndarray]) -> PlanningProblem:
    """Return the planning problem of a scene, the parameter values and a goal."""
    return PlanningProblem(scene=scene, start=np.array(settings['start'], float), goal=goal,
                           straight_length=float(settings['straight_length']),
                           config=parameters.planner_config(settings),
                           goal_direction=goal_direction)


def plan_motion(problem: PlanningProblem, result: PlanResult
                ) -> Tuple[Optional[follow.Motion], str]:
    """Return the follow-the-leader motion of a result's path, or None and why there is none."""
    robot = problem.config.robot
    arm = follow.ArmModel(num_links=robot.num_links, link_length=robot.link_length)
    try:
        return follow.compute_motion(result.path, arm, problem.straight_length,
                                     feed_step=FEED_STEP), ''
    except ValueError as error:
        return None, str(error)


def setpoint_index(times: np.ndarray, elapsed: float) -> int:
    """Return the motion frame to stream ``elapsed`` s after the start; the last one after."""
    return execution.frame_index(times, elapsed)


def plan_request(problem: PlanningProblem, continuation: Optional[execution.Continuation],
                 cancel: Callable[[], bool]) -> Tuple[PlanResult, float]:
    """
    Plan ``problem`` from where the arm is; return the result and the switch feed.

    The switch feed is the feed up to which the new motion equals the current one: the
    tip on the kept prefix of the current path. Without a motion (None) every plan is the
    paper's problem (+inf: the arm can take it anywhere). While the tip stays on the
    straight feed, common to every path, the whole planned part may change; beyond it,
    :func:`core.plan_continuation` keeps the longest prefix up to the tip's arc length
    after the stopping distance from which a feasible continuation exists.
    """
    if continuation is None:
        return core.plan(problem, cancel), math.inf
    straight = float(problem.straight_length)
    if continuation.earliest_arc <= straight + execution.FEED_TOLERANCE:
        return core.plan(problem, cancel), execution.feed_at_tip_arc(continuation.motion,
                                                                     straight)
    result, kept = core.plan_continuation(problem, continuation.path,
                                          continuation.earliest_arc, cancel)
    return result, execution.feed_at_tip_arc(continuation.motion, max(kept, straight))


def diagnostic_values(result: Optional[PlanResult], plan: Optional[Plan], cloud_stale: bool,
                      scene_warning: str = '', input_warning: str = '',
                      timing: Optional[Dict[str, float]] = None) -> Dict[str, object]:
    """
    Return the key -> value pairs of the node's status (docs/interface.md, /diagnostics).

    ``result`` is the attempt the status reports (the published plan's when None).
    """
    if result is None and plan is not None:
        result = plan.result
    values: Dict[str, object] = {'status': '', 'reason': '', 'variant': '', 'n': '',
                                 'P_long': '', 'max_psi_deg': '', 'min_d_obs': '',
                                 'J': '', 'J100': '', 'planning_ms': ''}
    if result is not None:
        values.update(status=result.status.value, reason=result.reason,
                      variant=result.variant, n=result.n, planning_ms=result.planning_ms)
        # Which planner produced the path: the winning variant above, the stage that found
        # it (mpemda, apf, complete, refine) and whether the configured variant fell back.
        for key in ('stage', 'found_by', 'first_feasible_ms', 'requested_variant'):
            if result.info.get(key) is not None:
                values[key] = result.info[key]
        values['fallback'] = bool(result.info.get('fallback', False))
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
    values['plan_published'] = plan is not None
    if plan is not None:
        # Which inputs the published plan answers.
        values.update(plan_input_seq=plan.input_seq,
                      plan_input_stamp_ns=plan.input_stamp_ns,
                      plan_planning_started_ns=plan.planning_started_ns,
                      plan_goal_stamp_ns=plan.goal_stamp_ns)
    values['cloud_stale'] = cloud_stale
    if scene_warning:
        values['scene_warning'] = scene_warning
    if input_warning:
        values['input_warning'] = input_warning
    if timing:
        # Where the node's time went for this plan (ms, worker clock): from accepting
        # the input to the published path, and each stage (docs/interface.md).
        values['input_to_path_ms'] = timing.get('input_to_path', '')
        values['stages_ms'] = ', '.join('%s %.2f' % (k, v) for k, v in timing.items()
                                        if k != 'input_to_path')
    return values


class Output:
    """
    Where the pipeline's results go: the node's publishers and logger, or a recorder.

    Subclasses implement :meth:`log`, :meth:`diagnostics`, :meth:`publish_path` and
    :meth:`publish_plan`; :meth:`report` and :meth:`reject` are built on them.
    """

    def __init__(self, store: InputStore) -> None:
        self.store = store
        self._last_report: Optional[tuple] = None     # the arguments of the last report

    def log(self, level: str, text: str) -> None:
        """Log ``text`` at ``level`` ('debug', 'info', 'warning' or 'error')."""
        raise NotImplementedError

    def diagnostics(self, level: str, message: str, values: Dict[str, object]) -> None:
        """Publish the node's status (level 'OK', 'WARN' or 'ERROR')."""
        raise NotImplementedError

    def publish_path(self, path: np.ndarray, frame_id: str, stamp_ns: int) -> None:
        """Publish the planned path, stamped with the newest input it answers."""
        raise NotImplementedError

    def publish_plan(self, plan: Plan, frame_id: str) -> None:
        """Publish the trajectory and the markers of a plan whose path is published."""
        raise NotImplementedError

    def report(self, level: str, message: str, result: Optional[PlanResult] = None,
               input_warning: str = '', timing: Optional[Dict[str, float]] = None) -> None:
        """
        Publish a status with the values of ``result``, the published plan and the arm.

        While the arm is blocked the level is ERROR and the message starts with
        ``holding: `` or ``retracting: `` and why (:meth:`Execution.status`).
        """
        store = self.store
        self._last_report = (level, message, result, input_warning, timing)
        values = diagnostic_values(result, store.plan, store.cloud_stale, store.scene_warning,
                                   input_warning, timing)
        values.update(store.execution.values())
        blocked_level, prefix = store.execution.status()
        if prefix:
            level, message = blocked_level, '%s; %s' % (prefix, message) if message else prefix
        self.diagnostics(level, message, values)

    def report_execution(self) -> None:
        """Publish the last status again with the arm's state now (a change, the repeat)."""
        last = self._last_report
        if last is not None:
            self.report(*last)

    def reject(self, what: str, reason: str, level: str = 'WARN') -> None:
        """Log a rejected input and report it on /diagnostics; the plan stays as it is."""
        self.log('warning', '%s rejected: %s' % (what, reason))
        self.report(level, '%s rejected: %s' % (what, reason), input_warning=reason)


class Pipeline:
    """
    The worker's side of the node: one request in, its outcome out (worker thread only).

    Parameters
    ----------
    store : InputStore
        The inputs (snapshots, staleness, requeueing, the published plan).
    output : Output
        Where paths, plans, statuses and log lines go.

    """

    def __init__(self, store: InputStore, output: Output) -> None:
        self.store = store
        self.output = output
        self.last_attempt_ok = False      # the last request ended with a published plan
        self.timing: Dict[str, float] = {}  # stage times of the last plan (ms)
        self._last_mark = 0.0             # perf_counter of the last stage mark
        self._deferred_log = ''           # an info line to log after the path
        self.cloud_cache: Optional[tuple] = None    # (settings key, points, PointCloud)
        self._latest: Optional[tuple] = None        # (key, scene, inputs) of latest_scene
        #: The execution's clock (the stream timer's): time.monotonic, or a test's.
        self.clock: Callable[[], float] = time.monotonic

    # ------------------------------------------------------------------ helpers
    def flush_log(self) -> None:
        """Log the message deferred until the path is published."""
        text, self._deferred_log = self._deferred_log, ''
        if text:
            self.output.log('info', text)

    def _mark(self, stage: str) -> None:
        """Record the time since the previous mark as ``stage`` (ms)."""
        now = time.perf_counter()
        self.timing[stage] = self.timing.get(stage, 0.0) + (now - self._last_mark) * 1e3
        self._last_mark = now

    def report_internal_error(self, error: Exception) -> None:
        """Report an exception of :meth:`handle`; the last plan stays published."""
        try:
            self.output.log('error', 'planning failed unexpectedly: %r; the last plan stays '
                            'published' % (error,))
            self.last_attempt_ok = False
            self.output.report('ERROR', 'internal error: %r' % (error,))
        except Exception:  # noqa: B902  never let a report kill the worker
            pass

    def cloud_obstacle(self, points: np.ndarray, settings: dict) -> scene_mod.PointCloud:
        """
        Return the PointCloud of a received cloud, built (KD-tree) once per message.

        Goal-only replans and the late-obstacle check reuse it.
        """
        key = (float(settings['cloud.inflation']), float(settings['cloud.voxel_size']))
        cached = self.cloud_cache
        if cached is not None and cached[0] == key and cached[1] is points:
            return cached[2]
        cloud = scene_mod.PointCloud(points=points, inflation=key[0], voxel_size=key[1],
                                     name='obstacle_cloud')
        self.cloud_cache = (key, points, cloud)
        return cloud

    def build_scene(self, snap: Snapshot) -> scene_mod.Scene:
        """Return the scene of a snapshot: base scene, markers, cloud, start and goal."""
        settings = snap.settings
        base = snap.base_scene
        obstacles = tuple(base.obstacles) + tuple(snap.markers)
        if snap.cloud is not None:
            obstacles += (self.cloud_obstacle(snap.cloud, settings),)
        return base.replace(obstacles=obstacles, start=np.array(settings['start'], float),
                            straight_length=float(settings['straight_length']),
                            goal=snap.goal, frame_id=str(settings['frame_id']))

    def latest_scene(self) -> Tuple[scene_mod.Scene, int]:
        """
        Return the scene of the newest inputs and its serial number (executor thread).

        For the stream guard, which runs where the obstacles arrive. The base scene, the
        marker obstacles, the cloud and the settings are replaced as a whole on every
        change: the scene is rebuilt, with the next serial number, when one of them is not
        the object it was built from.
        """
        store = self.store
        inputs = (store.base_scene, store.markers, store.cloud, store.settings)
        cached = self._latest
        if cached is not None and all(a is b for a, b in zip(cached[2], inputs)):
            return cached[1], cached[0]
        base, markers, cloud, settings = inputs
        obstacles = tuple(base.obstacles) + tuple(markers.values())
        if cloud is not None:
            obstacles += (self.cloud_obstacle(cloud, settings),)
        serial = 1 if cached is None else cached[0] + 1
        self._latest = (serial, base.replace(obstacles=obstacles), inputs)
        return self._latest[1], serial

    def _reload_scene_file(self, snap: Snapshot) -> None:
        """Reload scene_file for ``~/replan``; a missing or invalid file keeps the last scene."""
        name = str(snap.settings['scene_file'])
        try:
            base = parameters.load_base_scene(name)
        except (OSError, ValueError) as error:
            reason = 'cannot reload scene_file %r: %s; the last good scene is kept' % (
                name, error)
            self.store.scene_failed(reason)
            self.output.reject('scene_file', reason)
            return
        self.store.scene_reloaded(name, base)
        snap.base_scene = base

    # ------------------------------------------------------------------ one request
    def handle(self, kinds: Set[str], snap: Snapshot) -> None:
        """Answer one request: ``kinds`` changed since the last one, ``snap`` the inputs."""
        store, output = self.store, self.output
        preempt, settings = snap.preempt, snap.settings
        self.timing = {'wake': (snap.woken - snap.received) * 1e3}
        self._last_mark = snap.woken
        if 'replan' in kinds:
            self._reload_scene_file(snap)
        scene = self.build_scene(snap)
        goal = snap.goal
        if store.stale(preempt):
            store.requeue(kinds)
            return
        plan = store.plan
        arm = store.execution
        if kinds == {'obstacles'} and settings['replan_policy'] == 'on_invalid' and \
                plan is not None and self.last_attempt_ok and not arm.guard_blocked():
            reason = violation(plan, scene, float(settings['clearance']), arm.current_feed())
            self._mark('check')
            if reason is None:
                output.report('OK', 'SUCCEEDED: plan still valid for the new obstacles',
                              result=plan.result)
                return
            # Logged once the path is out (or the attempt ended): logging costs ~1 ms.
            self._deferred_log = 'replanning: %s' % reason
        reason = goal_problem(scene, goal)
        if reason:
            self.flush_log()
            store.restore_goal(snap.version)
            self.last_attempt_ok = store.plan is not None
            output.reject('goal', reason, level='ERROR')
            return
        problem = make_problem(scene, settings, goal, snap.goal_direction)
        self._mark('prepare')
        result, switch_feed = plan_request(problem, arm.continuation(),
                                           lambda: store.stale(preempt))
        self._mark('plan')
        if not result.succeeded:
            self.flush_log()  # before the outcome's own log lines
        if store.stopped:
            return
        if store.preempted(preempt):
            store.requeue(kinds)  # a newer goal, parameter or replan: drop, plan again
            return
        if result.status is PlanStatus.CANCELLED or store.cancel_requested:
            self.flush_log()
            self.last_attempt_ok = False
            output.log('warning', 'plan cancelled; the last plan stays published')
            # The values describe the plan that stays published, not the cancelled attempt.
            output.report('WARN', 'CANCELLED: cancelled by ~/cancel')
            return
        if not result.succeeded:
            self.last_attempt_ok = False
            if 'goal' in kinds:
                store.restore_goal(snap.version)
            output.log('warning', 'plan %s: %s; the last plan stays published' % (
                result.status.value, result.reason))
            output.report('ERROR', '%s: %s' % (result.status.value, result.reason),
                          result=result)
            return
        self._accept(problem, result, snap, kinds, switch_feed)

    def _accept(self, problem: PlanningProblem, result: PlanResult, snap: Snapshot,
                kinds: Set[str], switch_feed: float = math.inf) -> None:
        """
        Check and publish a SUCCEEDED result (path first), or drop it with the reason.

        ``switch_feed``: the new motion equals the current one up to this feed
        (:func:`plan_request`); the arm must not have passed it, unless it may retract.
        """
        store, output = self.store, self.output
        motion, error = plan_motion(problem, result)
        if motion is None:
            self.flush_log()
            output.log('error', 'no motion for the planned path: %s' % error)
        self._mark('motion')
        # The invariant: what will be published keeps the limits the result claims,
        # recomputed independently of the planner (mpemda_ros.invariants).
        violations = invariants.check_plan(problem, result, motion)
        self._mark('invariants')
        if violations:
            self._invariant_violated(result, snap, kinds, violations)
            return
        if store.changed_since(snap.version) and not store.preempted(snap.preempt):
            # Obstacles arrived while planning: the result must also clear the newest ones.
            newest = self.build_scene(dataclasses.replace(store.snapshot(),
                                                          goal=problem.goal))
            late = invariants.check_plan(dataclasses.replace(problem, scene=newest), result,
                                         motion)
            if late:
                self.flush_log()
                output.log('info', 'replanning: the plan violates obstacles that arrived '
                           'while planning: %s' % '; '.join(late))
                store.requeue(kinds | {'obstacles'})
                return
        if store.preempted(snap.preempt) and not store.stopped:
            store.requeue(kinds)  # stale while post-processing
            return
        refused = store.execution.reserve(switch_feed)
        if refused:
            self._not_taken(result, snap, kinds, refused)
            return
        try:
            self._publish(problem, result, motion, snap, switch_feed)
        finally:
            store.execution.release()   # a no-op once the plan is accepted

    def _not_taken(self, result: PlanResult, snap: Snapshot, kinds: Set[str],
                   reason: str) -> None:
        """Report a valid plan that the arm cannot take from where it is."""
        self.flush_log()
        self.last_attempt_ok = False
        if 'goal' in kinds:
            self.store.restore_goal(snap.version)
        self.output.log('warning', 'plan %s not taken: %s; the last plan stays published' % (
            result.status.value, reason))
        self.output.report('ERROR', 'NOT_TAKEN: %s' % reason, result=result)

    def _publish(self, problem: PlanningProblem, result: PlanResult,
                 motion: follow.Motion, snap: Snapshot, switch_feed: float) -> None:
        """Publish an accepted result: the path first, then the plan and the status."""
        store, output, settings = self.store, self.output, snap.settings
        robot = problem.config.robot
        arm = follow.ArmModel(num_links=robot.num_links, link_length=robot.link_length)
        # The path first: it is what clients wait for (and what the replanning latency is
        # measured to); the streaming arrays, the body clearance kept for the next validity
        # check, the trajectory and the markers follow. Once the path is out the plan is
        # finished even if a newer input arrives meanwhile (the worker then plans that), so
        # that joint_trajectory and planner_markers always match planned_path.
        frame_id = str(settings['frame_id'])
        output.publish_path(result.path, frame_id, int(snap.input_stamp_ns))
        self._mark('path')
        self.timing['input_to_path'] = (self._last_mark - snap.received) * 1e3
        self.flush_log()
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
        plan = make_plan(problem, result, motion, settings, snap)
        refused = store.execution.accept(plan, motion, result.path, execution.clearance_limit(
            float(settings['clearance']), plan.motion_clearance), switch_feed, self.clock())
        if refused:   # cannot happen after reserve(): the arm stayed behind switch_feed
            output.log('error', 'the arm did not take the plan: %s' % refused)
        output.publish_plan(plan, frame_id)
        store.accept_plan(plan, problem.goal, problem.goal_direction, plan.goal_stamp_ns)
        self.last_attempt_ok = True
        m = result.metrics
        output.log('info', 'plan %s: variant %s, n %s, P_long %.3f m, max psi %.2f deg, '
                   'min d_obs %.3f m, J x 100 %.3f, %.1f ms' % (
                       result.status.value, result.variant,
                       'n/a' if result.n is None else '%g' % result.n, m.P_long,
                       m.max_psi_deg, m.min_d_obs, m.J100, result.planning_ms))
        self._mark('after_path')
        output.report('OK', 'SUCCEEDED', result=result, timing=self.timing)

    def query(self, snap: Snapshot, goal: np.ndarray, goal_direction: Optional[np.ndarray],
              cancel: Callable[[], bool]) -> Tuple[Optional[np.ndarray], str]:
        """
        Plan to ``goal`` with the inputs of ``snap`` and publish nothing (``~/plan``).

        The same checks as a published plan: the goal check, the plan, its motion and the
        invariant. Returns ``(path, '')``, or ``(None, reason)`` when there is no path. Any
        thread: it reads the store's snapshot only (``cancel`` stops the planner).
        """
        scene = self.build_scene(dataclasses.replace(snap, goal=goal))
        reason = goal_problem(scene, goal)
        if reason:
            return None, reason
        problem = make_problem(scene, snap.settings, goal, goal_direction)
        result = core.plan(problem, cancel)
        if not result.succeeded:
            return None, '%s: %s' % (result.status.value, result.reason)
        motion, _ = plan_motion(problem, result)   # None fails the invariant with the reason
        violations = invariants.check_plan(problem, result, motion)
        if violations:
            return None, 'invariant violated: %s' % '; '.join(violations)
        return result.path, ''

    def _invariant_violated(self, result: PlanResult, snap: Snapshot, kinds: Set[str],
                            violations: List[str]) -> None:
        """Report a result that breaks its own claims; it is never published."""
        self.flush_log()
        self.last_attempt_ok = False
        if 'goal' in kinds:
            self.store.restore_goal(snap.version)
        text = '; '.join(violations)
        self.output.log('error', 'plan %s by %s NOT published: invariant violated: %s; the '
                        'last plan stays published' % (result.status.value, result.variant,
                                                       text))
        self.output.report('ERROR', 'INVARIANT_VIOLATED: %s' % text, result=result)


def make_plan(problem: PlanningProblem, result: PlanResult, motion: follow.Motion,
              settings: Dict[str, object], snap: Snapshot) -> Plan:
    """Return the Plan of an accepted result: cable displacements, setpoint times, bounds."""
    displacements = np.asarray(cables.slider_displacements(
        motion.alpha, motion.theta, parameters.cable_model(settings)))
    times = np.asarray(motion.time_from_start(float(settings['feed_speed'])), float)
    return Plan(result=result, problem=problem, motion=motion, displacements=displacements,
                times=times, body_clearance=body_clearance(problem.scene, motion),
                motion_clearance=execution.window_clearance(
                    problem.scene, motion, 0.0, motion.feed_end, float(settings['clearance'])),
                input_seq=int(snap.version), input_stamp_ns=int(snap.input_stamp_ns),
                planning_started_ns=int(snap.planning_started_ns),
                goal_stamp_ns=int(snap.goal_stamp_ns))
