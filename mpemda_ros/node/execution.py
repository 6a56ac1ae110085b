"""
Where the arm is and what it does next: the node's execution state (plain Python, no rclpy).

The arm's state is one number, the feed: the platform's travel from the initial pose (the
coordinate of :attr:`mpemda_ros.follow.Motion.feeds`; ``base_feed = start_x + feed - N L``).
Every path of a problem starts with the same start point and straight feed, and the
follow-the-leader motions of two paths are equal at every feed at which the tip is on
their common prefix (the body lies behind the tip, on the path). A new plan that keeps the
path up to the tip's arc length s therefore continues the old motion from the current feed
without a jump, as long as the tip has not passed s (:func:`feed_at_tip_arc`).

:class:`Execution` is the state machine of one arm:

* ``idle`` (no motion, or one not started: ``execution.auto_start`` false), ``moving``
  (feed increasing at ``feed_speed``), ``holding`` (``~/hold``, a blocked motion, stale
  feedback), ``retracting`` (feed decreasing along the current motion) and ``done`` (the tip
  on the goal);
* open loop the feed is the node's own stream, closed loop it follows a measured
  ``base_feed`` (:meth:`Execution.feedback`), and stale feedback holds the arm;
* the stream guard (:meth:`Execution.tick`): before every setpoint, the body over the feeds
  up to the stopping distance ahead must clear the latest scene by the clearance limit
  (:func:`clearance_limit`, the same limit as the ``on_invalid`` check); otherwise the arm
  holds where it is (the last streamed pose, checked clear before), and with
  ``on_blocked: retract`` an obstacle that already reaches the body makes the arm retract
  along the motion until it is clear.

Times are ``time.monotonic()`` seconds passed in by the caller, so that the tests run the
machine on a virtual clock.
"""

import dataclasses
import math
import threading
from typing import Any, Dict, List, Optional, Tuple

from mpemda_ros import follow
import numpy as np

IDLE, MOVING, HOLDING, RETRACTING, DONE = 'idle', 'moving', 'holding', 'retracting', 'done'
#: The values of ``/diagnostics`` ``execution``.
STATES = (IDLE, MOVING, HOLDING, RETRACTING, DONE)
#: What a blocked arm does (``execution.on_blocked``).
ON_BLOCKED = ('hold', 'retract')
#: A clearance this far below the limit is a violation (rounding of the distance bounds).
LIMIT_TOLERANCE = 1e-6
#: Resolution of the guard's clearance bound along the links (m), as the motion's own.
GUARD_SPACING = 0.02
#: The guard checks this many stopping distances ahead at once and then only again when
#: the window leaves the checked range or the scene changes.
GUARD_LOOKAHEAD = 2.0
#: Feeds this close are the same feed (m).
FEED_TOLERANCE = 1e-9


def frame_index(samples: np.ndarray, value: float) -> int:
    """
    Return the index of the last sample <= ``value`` of sorted ``samples`` (0 before).

    The frame of a motion that is streamed at a feed (``samples`` = the feeds), or at a
    time from its start (``samples`` = the setpoint times); the last frame after the end.
    """
    return int(np.clip(np.searchsorted(samples, value, side='right') - 1, 0,
                       len(samples) - 1))


def clearance_limit(clearance: float, planned: float) -> float:
    """
    Return the body clearance below which new obstacles invalidate a motion.

    ``clearance`` is the parameter, ``planned`` the body clearance of the motion in the
    scene it was planned in: a plan accepted closer than the clearance (the body is not
    part of Eq. 8) is held to what it had.
    """
    return min(float(clearance), float(planned)) - LIMIT_TOLERANCE


def stopping_distance(feed_speed: float, time_budget: float, margin: float) -> float:
    """Return ``feed_speed * (time_budget + margin)``: the feed travelled while replanning."""
    return float(feed_speed) * (float(time_budget) + float(margin))


def tip_arc(motion: follow.Motion, feed: float) -> float:
    """
    Return the tip's arc length along the path from its start point at ``feed``.

    The motion's path parameters are measured on the path extended by N L behind the
    start (:mod:`mpemda_ros.follow`); linear between the samples (the tip moves along one
    segment between two vertex events).
    """
    arm_length = _arm_length(motion)
    return float(np.interp(feed, motion.feeds, motion.params[:, -1])) - arm_length


def feed_at_tip_arc(motion: follow.Motion, arc: float) -> float:
    """Return the first feed at which the tip reaches arc length ``arc`` (inverse of tip_arc)."""
    tips = np.maximum.accumulate(motion.params[:, -1]) - _arm_length(motion)
    i = int(np.searchsorted(tips, arc, side='left'))
    if i <= 0:
        return float(motion.feeds[0])
    if i >= len(tips):
        return float(motion.feeds[-1])
    span = tips[i] - tips[i - 1]
    t = 0.0 if span <= 0 else (arc - tips[i - 1]) / span
    return float(motion.feeds[i - 1] + t * (motion.feeds[i] - motion.feeds[i - 1]))


def path_from(path: np.ndarray, arc: float) -> np.ndarray:
    """
    Return the part of a polyline from arc length ``arc`` (from its first point) on.

    The point at ``arc`` (interpolated on its segment), then the later vertices; the whole
    path for ``arc <= 0``, its last point beyond its end.
    """
    pts = np.asarray(path, float)
    if arc <= 0.0 or len(pts) < 2:
        return pts
    arcs = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    i = int(np.searchsorted(arcs, arc, side='right'))
    if i >= len(pts):
        return pts[-1:]
    t = (arc - arcs[i - 1]) / (arcs[i] - arcs[i - 1])
    return np.vstack([pts[i - 1] + t * (pts[i] - pts[i - 1]), pts[i:]])


def _arm_length(motion: follow.Motion) -> float:
    """Return N L of a motion (from its first frame: consecutive joints are L apart)."""
    first = np.asarray(motion.joints[0])
    return float(np.sum(np.linalg.norm(np.diff(first, axis=0), axis=1)))


def window(motion: follow.Motion, low: float, high: float) -> np.ndarray:
    """
    Return the frames of ``motion`` that cover the feeds [low, high], (F, N+1, 3).

    From the frame streamed at ``low`` to the first frame at or beyond ``high``: the
    sampled motion between them is what the arm passes through.
    """
    first = frame_index(motion.feeds, low)
    last = int(np.searchsorted(motion.feeds, high, side='left'))
    last = min(max(last, first), len(motion.feeds) - 1)
    return np.asarray(motion.joints[first:last + 1])


def window_clearance(scene: Any, motion: follow.Motion, low: float, high: float,
                     threshold: Optional[float] = None) -> float:
    """
    Return the guaranteed body clearance over the feeds [low, high] of ``motion``.

    With ``threshold``, the bound stops being refined once it is certain to be at least
    that (follow.body_clearance): the guard only asks whether the limit is kept.
    """
    return float(follow.body_clearance(scene, window(motion, low, high),
                                       spacing=GUARD_SPACING, threshold=threshold))


def nearest_obstacle(scene: Any, joints: np.ndarray) -> Tuple[str, int, np.ndarray, float]:
    """
    Return (obstacle name, link, point, distance) of the body point nearest an obstacle.

    ``joints`` (N+1, 3) is one pose; the links are sampled every GUARD_SPACING. The link
    is numbered from 1 (joint 0 to joint 1); the name is the obstacle's (or the wall's).
    """
    joints = np.asarray(joints, float)
    count = max(2, int(math.ceil(np.max(np.linalg.norm(np.diff(joints, axis=0), axis=1))
                                 / GUARD_SPACING)) + 1)
    t = np.linspace(0.0, 1.0, count)[:, None, None]
    points = (joints[:-1][None] * (1 - t) + joints[1:][None] * t).reshape(-1, 3)
    links = np.tile(np.arange(1, len(joints)), count)
    distances = scene.distances_by_obstacle(points)
    if distances.shape[1] == 0:
        return '', 0, joints[-1].copy(), math.inf
    row, column = np.unravel_index(int(np.argmin(distances)), distances.shape)
    return (obstacle_names(scene)[column], int(links[row]), points[row].copy(),
            float(distances[row, column]))


def obstacle_names(scene: Any) -> List[str]:
    """
    Return the names of a scene's obstacles, then of its walls, as the node reports them.

    In the column order of ``scene.distances_by_obstacle``; an unnamed obstacle is named
    by its type, an unnamed wall ``wall <i>``.
    """
    return [getattr(o, 'name', '') or type(o).__name__ for o in scene.obstacles] + \
        [getattr(w, 'name', '') or 'wall %d' % i for i, w in enumerate(scene.walls)]


@dataclasses.dataclass(frozen=True)
class ExecutionConfig:
    """
    The parameters of the execution (``feed_speed``, ``setpoint_rate``, ``execution.*``).

    ``stopping`` is the stopping distance (:func:`stopping_distance`); ``start_x`` and
    ``arm_length`` (N L) convert the feed to ``base_feed`` and back.
    """

    feed_speed: float = 0.5
    setpoint_rate: float = 20.0
    stopping: float = 0.75
    auto_start: bool = True
    on_blocked: str = 'hold'
    closed_loop: bool = False
    feedback_timeout: float = 0.5
    start_x: float = 0.0
    arm_length: float = 16.0

    @property
    def step(self) -> float:
        """Return the largest feed change between two setpoints, feed_speed / setpoint_rate."""
        return self.feed_speed / self.setpoint_rate

    def base_feed(self, feed: float) -> float:
        """Return the ``base_feed`` joint value (x of joint 0) at a feed."""
        return self.start_x + feed - self.arm_length

    def feed_of(self, base_feed: float) -> float:
        """Return the feed of a ``base_feed`` joint value (inverse of :meth:`base_feed`)."""
        return base_feed - self.start_x + self.arm_length


@dataclasses.dataclass(frozen=True)
class Setpoint:
    """What to stream now: frame ``index`` of ``motion``, at ``feed``."""

    motion: follow.Motion
    index: int
    feed: float
    plan: object = None


@dataclasses.dataclass(frozen=True)
class Continuation:
    """
    What a new plan must keep of the current one (:meth:`Execution.continuation`).

    ``path`` is the current path, ``feed`` the arm's feed now, ``earliest_arc`` the tip's
    arc length once the arm has travelled the stopping distance (or now, when it is not
    moving): a plan keeps the path up to there.
    """

    path: np.ndarray
    motion: follow.Motion
    feed: float
    earliest_arc: float


class Execution:
    """
    The execution state of the arm (thread safe: the executor ticks, the worker accepts).

    Parameters
    ----------
    config : ExecutionConfig

    """

    def __init__(self, config: ExecutionConfig) -> None:
        self.lock = threading.RLock()
        self.config = config
        self.plan: object = None               # the plan streamed (planning.Plan)
        self.motion: Optional[follow.Motion] = None
        self.path: Optional[np.ndarray] = None
        self.limit = -math.inf                 # the guard's clearance limit of the motion
        self.feed = 0.0                        # the feed streamed last
        self._direction = 1                    # +1 forward, -1 retracting
        self._retract_to = 0.0
        self._pending: Optional[tuple] = None  # (plan, motion, path, limit) after a retract
        self._cap = math.inf                   # the stream stays behind it (reserve)
        self._started = False
        self._user_hold = False
        self._block = ''                       # why the guard stops the arm
        self._inside = False                   # an obstacle reaches the body now
        self._stale = ''                       # why the feedback is not usable
        self._measured: Optional[Tuple[float, float]] = None   # (feed, time) of feedback
        self._synced = False                   # the stream follows fresh feedback
        self._anchor: Optional[Tuple[float, float]] = None     # (time, feed) of open loop
        self._checked: Optional[tuple] = None  # (scene key, motion, low, high) found clear
        self._refused: Optional[tuple] = None  # (scene key, motion, feed) found blocked
        self.changed = False                   # the state or its reason changed at a tick
        self._last_tick: Optional[float] = None

    # ------------------------------------------------------------------ reads
    @property
    def state(self) -> str:
        """Return one of :data:`STATES`."""
        with self.lock:
            if self.motion is None:
                return IDLE
            free = self._started and not self._user_hold and not self._stale
            if free and self._direction < 0:
                return RETRACTING
            if not self._started:
                return IDLE
            if not free or self._block:
                return HOLDING
            if self.feed >= self.motion.feed_end - FEED_TOLERANCE:
                return DONE
            return MOVING

    def reason(self) -> str:
        """Return why the arm is holding or retracting ('' when it is not)."""
        with self.lock:
            if self._stale:
                return self._stale
            if self._block:
                return self._block
            if self._direction < 0 and self._pending is not None:
                return 'retracting to feed %.3f m, where the new plan continues' % (
                    self.config.base_feed(self._retract_to))
            if self._user_hold and self.motion is not None:
                return 'held by ~/hold'
            return ''

    def active(self) -> bool:
        """
        Return whether the arm is in a motion (moving, holding or retracting).

        The motion then needs the stream's ticks, for the guard and the feed, whether or
        not setpoints are streamed: a controller may run ``joint_trajectory`` instead.
        """
        return self.state in (MOVING, HOLDING, RETRACTING)

    def blocked(self) -> bool:
        """Return whether the latest scene or stale feedback stops the motion."""
        with self.lock:
            return bool(self._block or self._stale)

    def guard_blocked(self) -> bool:
        """Return whether the latest scene stops the motion (a replan is needed)."""
        with self.lock:
            return bool(self._block)

    def current_feed(self) -> float:
        """Return where the arm is: the measured feed when closed loop, else the stream's."""
        with self.lock:
            if self.config.closed_loop and self._measured is not None:
                return self._measured[0]
            return self.feed

    def status(self) -> Tuple[str, str]:
        """
        Return (level, message prefix) of the node's status for the execution.

        ERROR ``holding: ...`` or ``retracting: ...`` while the motion is blocked or the
        feedback is stale, else ('OK', '').
        """
        with self.lock:
            if not self.blocked():
                return 'OK', ''
            doing = RETRACTING if self.state == RETRACTING else HOLDING
            return 'ERROR', '%s: %s' % (doing, self.reason())

    def values(self) -> Dict[str, object]:
        """Return the diagnostics values ``execution``, ``feed`` and the reason."""
        with self.lock:
            values: Dict[str, object] = {
                'execution': self.state,
                'feed': self.config.base_feed(self.current_feed()),
                'setpoint_feed': self.config.base_feed(self.feed)}
            reason = self.reason()
            if reason:
                values['execution_reason'] = reason
            return values

    def continuation(self) -> Optional[Continuation]:
        """
        Return what a new plan must keep, or None when it may start afresh (no motion yet).

        The earliest arc is the tip's arc length at the feed the arm reaches after the
        stopping distance when it moves (not the arc now plus that distance: along a bend
        the tip can move along the path faster than the platform feeds), or its arc now
        when it does not move.
        """
        with self.lock:
            if self.motion is None or self.path is None:
                return None
            feed = max(self.feed, self.current_feed())
            ahead = feed
            if self.state == MOVING:
                ahead = min(feed + self.config.stopping, self.motion.feed_end)
            return Continuation(path=self.path, motion=self.motion, feed=feed,
                                earliest_arc=tip_arc(self.motion, ahead))

    def trajectory(self) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return (positions (T, 1+2N), times (T,)) of the motion from the current state.

        Time 0 is now, at the frame streamed now; a pending retraction comes first (the
        current motion backward to the feed where the new plan continues), then the
        motion forward to its end. Times are feed distances over ``feed_speed``.
        """
        with self.lock:
            speed = self.config.feed_speed
            if self._pending is not None and self._direction < 0:
                old = self.motion
                first = frame_index(old.feeds, self.feed)
                last = frame_index(old.feeds, self._retract_to)
                back = np.arange(first, last - 1, -1)
                new = self._pending[1]
                start = frame_index(new.feeds, self._retract_to)
                back_times = (self.feed - old.feeds[back]) / speed
                t0 = (self.feed - self._retract_to) / speed
                fwd_times = t0 + np.maximum(new.feeds[start + 1:] - self._retract_to, 0) / speed
                return (np.vstack([old.positions[back], new.positions[start + 1:]]),
                        np.concatenate([np.maximum(back_times, 0.0), fwd_times]))
            motion = self.motion
            first = frame_index(motion.feeds, self.feed)
            times = np.maximum(motion.feeds[first:] - self.feed, 0.0) / speed
            return motion.positions[first:], times

    # ------------------------------------------------------------------ commands
    def configure(self, config: ExecutionConfig, now: float) -> None:
        """Apply new parameters (the open-loop clock restarts from the current feed)."""
        with self.lock:
            if config.closed_loop != self.config.closed_loop:
                self._measured, self._synced = None, False
            self.config = config
            self._stale = ''
            self._anchor = (now, self.feed)

    def reserve(self, switch_feed: float) -> str:
        """
        Keep the arm from passing ``switch_feed`` until :meth:`accept` or :meth:`release`.

        Returns '' when a plan that continues at ``switch_feed`` can be accepted, else why
        not (the arm is beyond it and may not retract). The worker calls it before it
        publishes the path of such a plan, so that the arm is still on the kept prefix
        when the plan is accepted.
        """
        with self.lock:
            if self.motion is not None and self.feed > switch_feed + FEED_TOLERANCE and \
                    self.config.on_blocked != 'retract':
                return ('the new plan continues at feed %.3f m, behind the arm (%.3f m), '
                        'and execution.on_blocked is hold' % (
                            self.config.base_feed(switch_feed),
                            self.config.base_feed(self.feed)))
            self._cap = float(switch_feed)
            return ''

    def release(self) -> None:
        """Undo :meth:`reserve` (the plan was not accepted)."""
        with self.lock:
            self._cap = math.inf

    def accept(self, plan: object, motion: follow.Motion, path: np.ndarray, limit: float,
               switch_feed: float, now: float) -> str:
        """
        Make a new motion the current one; return '' or why it cannot be.

        ``switch_feed`` is the feed up to which the new motion equals the current one (the
        tip on the kept prefix; +inf for the first plan). When the arm is there or before,
        the new motion continues from the current feed; beyond it the arm first retracts
        to it along the current motion, when ``on_blocked`` is ``retract``. A plan accepted
        while the arm does not move (idle, done) starts it when ``auto_start``; a hold by
        ``~/hold`` stays, a block is lifted (the guard checks the new motion at once).
        """
        with self.lock:
            self._cap = math.inf
            resting = not self._started or self.state in (IDLE, DONE)
            if self.motion is not None and self.feed > switch_feed + FEED_TOLERANCE:
                if self.config.on_blocked != 'retract':
                    return ('the new plan continues at feed %.3f m, behind the arm (%.3f m), '
                            'and execution.on_blocked is hold' % (
                                self.config.base_feed(switch_feed),
                                self.config.base_feed(self.feed)))
                self._pending = (plan, motion, np.asarray(path, float), float(limit))
                self._retract_to = float(switch_feed)
                self._direction = -1
            else:
                self._install(plan, motion, path, limit)
            self._block, self._inside, self._refused = '', False, None
            if resting:
                self._started = self.config.auto_start
            self._anchor = (now, self.feed)
            return ''

    def _install(self, plan: object, motion: follow.Motion, path: np.ndarray,
                 limit: float) -> None:
        self.plan, self.motion, self.limit = plan, motion, float(limit)
        self.path = np.asarray(path, float)
        self.feed = min(self.feed, motion.feed_end)
        self._pending, self._direction, self._checked = None, 1, None

    def hold(self, now: float) -> Tuple[bool, str]:
        """Stop the motion where it is (``~/hold``); return (success, message)."""
        with self.lock:
            if self.motion is None:
                return False, 'no motion'
            self._user_hold = True
            self._anchor = (now, self.feed)
            return True, 'holding at feed %.3f m' % self.config.base_feed(self.feed)

    def resume(self, now: float) -> Tuple[bool, str]:
        """Restart the motion (``~/resume``, or start one not started); (success, message)."""
        with self.lock:
            if self.motion is None:
                return False, 'no motion'
            self._user_hold, self._started = False, True
            self._anchor = (now, self.feed)
            if self._stale or self._block:
                return False, 'still holding: %s' % self.reason()
            return True, '%s from feed %.3f m' % (
                self.state, self.config.base_feed(self.feed))

    def feedback(self, base_feed: float, now: float) -> None:
        """Record a measured ``base_feed`` (closed loop; ignored open loop)."""
        with self.lock:
            if self.config.closed_loop and math.isfinite(base_feed):
                self._measured = (self.config.feed_of(float(base_feed)), now)

    # ------------------------------------------------------------------ the stream
    def tick(self, now: float, scene: Any = None, scene_key: object = None
             ) -> Optional[Setpoint]:
        """
        Advance the arm by one setpoint and return it (None without a motion).

        The feed moves toward where the clock (open loop) or the measured feed (closed
        loop) puts it, by at most ``feed_speed / setpoint_rate``; with a ``scene`` (the
        latest, identified by ``scene_key``) the guard may hold the arm first. Closed loop,
        nothing is commanded before the first feedback (None), and stale feedback holds
        the last setpoint.
        :attr:`changed` tells whether the state or its reason changed.
        """
        with self.lock:
            if self.motion is None:
                return None
            before = (self.state, self.reason())
            # A tick two periods late: the executor was starved, and feedback that arrived
            # meanwhile may still wait behind this callback; it does not make the feedback
            # stale now.
            late = self._last_tick is not None and \
                now - self._last_tick > 2.0 / self.config.setpoint_rate
            self._last_tick = now
            self._check_feedback(now, late)
            if self.config.closed_loop and self._measured is None:
                self.changed = (self.state, self.reason()) != before
                return None     # nothing to command before the arm says where it is
            target = self._target(now)
            if scene is not None and self._started:
                target = self._guard(scene, scene_key, target)
            self._advance(target, now)
            self.changed = (self.state, self.reason()) != before
            return Setpoint(self.motion, frame_index(self.motion.feeds, self.feed),
                            self.feed, self.plan)

    def _check_feedback(self, now: float, late: bool = False) -> None:
        config = self.config
        if not config.closed_loop:
            self._stale = ''
            return
        if self._measured is None:
            self._stale = 'no feedback yet (execution.feedback_topic)'
        elif now - self._measured[1] > config.feedback_timeout and late and not self._stale:
            return      # judged at the next tick on time
        elif now - self._measured[1] > config.feedback_timeout:
            self._stale = 'feedback stale: no base_feed for %.2f s (execution.' \
                'feedback_timeout %g s)' % (now - self._measured[1], config.feedback_timeout)
        else:
            if self._stale or not self._synced:
                # The stream continues from where the arm is.
                self.feed = min(max(self._measured[0], 0.0), self.motion.feed_end)
                self._synced = True
            self._stale = ''
        if self._stale:
            self._synced = False

    def _moving(self) -> bool:
        """Return whether the arm may change its feed now (before the guard)."""
        return self._started and not self._user_hold and not self._stale and \
            (self._direction < 0 or not self._block)

    def _target(self, now: float) -> float:
        """Return the next feed without the guard (at most one step from the last one)."""
        config, feed = self.config, self.feed
        if not self._moving():
            self._anchor = (now, feed)
            return feed
        step, direction = config.step, self._direction
        if config.closed_loop:
            # One step ahead of the measured feed, never back behind the last setpoint.
            goal = self._measured[0] + direction * step
        else:
            if self._anchor is None:
                self._anchor = (now, feed)
            goal = self._anchor[1] + direction * config.feed_speed * (now - self._anchor[0])
        if direction > 0:
            target = min(max(goal, feed), feed + step, self.motion.feed_end,
                         max(self._cap, feed))
        else:
            target = max(min(goal, feed), feed - step, self._retract_to)
        return target

    def _guard(self, scene: Any, key: object, target: float) -> float:
        """Return ``target``, or the current feed when the latest scene blocks the way."""
        motion, feed, config = self.motion, self.feed, self.config
        if self._direction < 0 and self._moving():
            return self._guard_retract(scene, target)
        # The next step and the stopping distance beyond it, also while held (the block
        # is lifted only when the arm could move on).
        high = min(feed + config.step + config.stopping, motion.feed_end)
        checked = self._checked
        if checked is not None and checked[0] == key and checked[1] is motion and \
                checked[2] <= feed and high <= checked[3]:
            return target                       # verified clear in this scene before
        refused = self._refused
        if refused is not None and refused[0] == key and refused[1] is motion and \
                refused[2] == feed:
            return feed                         # still blocked in the same scene
        span = min(max(feed + GUARD_LOOKAHEAD * config.stopping, high), motion.feed_end)
        if window_clearance(scene, motion, feed, span, self.limit) >= self.limit:
            self._checked, self._refused = (key, motion, feed, span), None
            self._block, self._inside = '', False
            return target
        if span > high and window_clearance(scene, motion, feed, high,
                                            self.limit) >= self.limit:
            self._checked, self._refused = (key, motion, feed, high), None
            self._block, self._inside = '', False
            return target
        self._checked, self._refused = None, (key, motion, feed)
        frames = window(motion, feed, high)
        here = motion.joints[frame_index(motion.feeds, feed)]
        name, link, point, distance = nearest_obstacle(scene, here)
        if distance < self.limit:
            self._inside = True
            self._block = 'obstacle %s reaches link %d at %s (distance %.3f < %.3f)' % (
                name, link, np.round(point, 3).tolist(), distance, self.limit)
            if config.on_blocked == 'retract' and self._pending is None and feed > 0.0:
                self._direction, self._retract_to = -1, 0.0
                self._refused = None
        else:
            self._inside = False
            # For the message: the frame whose joints come nearest (one distance query).
            near = scene.distance(frames.reshape(-1, 3)).reshape(frames.shape[:2])
            worst = int(np.argmin(near.min(axis=1)))
            name, link, point, distance = nearest_obstacle(scene, frames[worst])
            self._block = 'the motion ahead brings link %d within %.3f of %s at %s ' \
                '(clearance %.3f)' % (link, distance, name or 'an obstacle',
                                      np.round(point, 3).tolist(), self.limit)
        return feed

    def _guard_retract(self, scene: Any, target: float) -> float:
        """Return the next feed of a retraction, or the current one where it must stop."""
        motion, feed = self.motion, self.feed
        first, last = frame_index(motion.feeds, target), frame_index(motion.feeds, feed)
        if self._pending is None:
            # Away from an obstacle that reaches the body: until the body is clear, and
            # never into a pose nearer to an obstacle than the one it leaves.
            here = nearest_obstacle(scene, motion.joints[last])[3]
            if here >= self.limit:                  # the arm is clear: hold there
                self._direction, self._inside = 1, False
                self._checked = self._refused = None
                return feed
            if nearest_obstacle(scene, motion.joints[first])[3] >= \
                    min(self.limit, here) - GUARD_SPACING:
                return target
        elif follow.body_clearance(scene, motion.joints[first:last + 1],
                                   spacing=GUARD_SPACING, threshold=self.limit) >= self.limit:
            return target                           # back to where a new plan continues
        self._block = 'cannot retract: the motion behind comes within the clearance ' \
            'of an obstacle'
        self._direction = 1
        return feed

    def _advance(self, target: float, now: float) -> None:
        self.feed = float(target)
        if self._direction < 0 and self.feed <= self._retract_to + FEED_TOLERANCE:
            self.feed = self._retract_to
            if self._pending is not None:
                self._install(*self._pending)
            else:
                self._direction = 1
            self._anchor = (now, self.feed)
