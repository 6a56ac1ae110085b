"""
The walk: the readable reference of the MPE-MDA step rule and of the end tests.

A walk goes point by point from its origin toward its attraction point (the goal for
forward walks, the knee or the start for backward ones). Each step searches the selection
range after the current state (:mod:`.search`) and moves to its choice; before each step,
and after it, the end tests of the walk apply, in this order:

* before a step: cancelled; the final connection (the target within one step: closed by a
  straight segment, by ``final_connection`` only when that segment lies in the selection
  range); the step cap; the length budget (twice the feasible P_long); AUTO's bound;
* after a step: collision (the choice is inside an obstacle); orbit (a full turn of heading
  within :data:`NEAR_TURNS` smallest turning radii of the target); stall (no progress for
  one full turn at the smallest turning radius, plus :data:`PATIENCE_SLACK` steps:
  ORBITING near the target, LOCAL_MINIMUM far from it).

The junction of a backward path with the straight feed is tested with the final connection
(the first point's range at the knee). With a committed prefix (``problem.committed``) the
walks plan from its end, the junction, instead of the knee: forward walks start there with
their first cap about ``problem.junction_direction``, backward walks are attracted to it
and close on it only within the first point's range about that direction, whatever
``final_connection`` says (the arm already moves along the prefix: the junction's deflection
is not free). :mod:`.batch` runs many walks at once with these same rules (the functions
below), vectorized over a leading walk axis.
"""

import math
from typing import List, Optional, Tuple

from mpemda_ros import selection
from mpemda_ros.evaluation import junction_in_range
from mpemda_ros.planners.mpemda.field import PotentialField
from mpemda_ros.planners.mpemda.search import (
    Cap, Choice, norms, search_alone, search_caps_steps, SEGMENT_SAMPLES, serve,
    SPECULATE_PATCHES, surfaces)
from mpemda_ros.problem import CancelCallback, PlanningProblem, PlanStatus
import numpy as np

#: Candidates per cap in the VS look-ahead step.
LOOKAHEAD_CANDIDATES = 60
#: Within this many longest steps of the target the look-ahead rule steps greedily: the
#: look-ahead's two-step rate favours short steps, which end in a sharp closing segment.
LOOKAHEAD_HORIZON = 3.0
#: The end game (``final_connection='endgame'``) prefers closing steps within this many
#: longest steps of the target.
ENDGAME_STEPS = 2.0
#: A full turn of heading within this many smallest turning radii of the target is an orbit.
NEAR_TURNS = 3.0
#: Steps without progress allowed beyond one full turn at the smallest turning radius.
PATIENCE_SLACK = 2

#: The reasons of a walk's end (the walks alone and the batches word them alike).
CANCELLED = 'cancelled by the caller'
STEP_CAP = 'step cap of %d reached %.2f from the target'
OVER_BUDGET = 'path longer than %.1f (%.2f planned, %.2f still to go): no admissible path ' \
    'within the length budget'
NO_RANGE = 'no admissible selection range at step %d'
COLLIDING = 'step %d enters an obstacle: every candidate of the selection range is inside one'
CIRCLED = 'circling the target: turned a full circle within %.2f of it without coming ' \
    'within one step (%.2f away)'
STALLED = {PlanStatus.ORBITING: 'circling the target: no progress for %d steps at %.2f from it',
           PlanStatus.LOCAL_MINIMUM: 'no progress toward the target for %d steps at %.2f '
           'from it'}


# The rules of the end tests. The comparisons take plain numbers (a walk) or arrays over
# walks (a batch) alike.

def length_budget(problem: PlanningProblem, offset: np.ndarray) -> float:
    """
    Return the longest planned part worth searching: twice the feasible P_long.

    ``offset`` is the walk's target minus its origin; the prefix (straight feed and
    committed rows) is part of P_long.
    """
    low, high = problem.length_bounds
    return 2.0 * max(high - problem.prefix_length, 1e-9) + float(np.linalg.norm(offset))


def turning_radius(link_length: float, psi_max: float) -> float:
    """Return the smallest turning radius of a walk, L / (2 sin(psi_max / 2))."""
    return link_length / (2.0 * math.sin(psi_max / 2.0))


def near_radius(turning: float) -> float:
    """Return the distance from the target within which turning counts toward an orbit."""
    return NEAR_TURNS * turning


def patience(turning: float, shortest_step: float) -> int:
    """Return the steps without progress allowed: one full turn at the smallest radius."""
    return int(math.ceil(2.0 * math.pi * turning / shortest_step)) + PATIENCE_SLACK


def within_reach(remaining, reach):
    """Return whether the target (``remaining`` away) is within one step of ``reach``."""
    return remaining <= reach + 1e-12


def in_endgame(remaining, longest_step):
    """Return whether the end game's closing preference applies (``final_connection``)."""
    return remaining <= ENDGAME_STEPS * longest_step


def over_budget(travelled, remaining, budget):
    """Return whether even a straight completion would exceed the length budget."""
    return travelled + remaining > budget


def collides(d_obs):
    """Return whether a chosen point is inside an obstacle."""
    return d_obs <= 0.0


def near_target(distance, near: float):
    """Return whether a point ``distance`` from the target lies within the orbit radius."""
    return distance < near


def turn_angle(cosine):
    """
    Return the heading change (rad) of two unit steps whose dot product is ``cosine``.

    A plain number (a walk, once a step) with ``math``, several times faster there than
    numpy's scalar path; an array (a batch) with numpy.
    """
    if isinstance(cosine, float):
        return math.acos(min(max(cosine, -1.0), 1.0))
    return np.arccos(np.clip(cosine, -1.0, 1.0))


def circled(turned):
    """Return whether the heading turned a full circle near the target."""
    return turned > 2.0 * math.pi


def progressed(distance, best_distance):
    """Return whether a step came closer to the target than every earlier one."""
    return distance < best_distance - 1e-9


#: The junction direction of the paper's problem: +X, the straight feed's.
FEED_AXIS = np.array([1.0, 0.0, 0.0])
FEED_AXIS.setflags(write=False)


def along(vectors: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """
    Return the components of ``vectors`` (..., 3) along the unit ``axis`` (3,).

    On +X this is the x component to the bit (the products with 1 and 0 are exact).
    """
    return vectors[..., 0] * axis[0] + vectors[..., 1] * axis[1] + vectors[..., 2] * axis[2]


def closing_in_range(delta: np.ndarray, axis: np.ndarray, cos_half: np.ndarray,
                     cos_junction: np.ndarray,
                     junction_axis: np.ndarray = FEED_AXIS) -> np.ndarray:
    """
    Return whether the closing segments lie in their selection ranges, shape (J,).

    The segment ``delta`` (J, 3), from the last point to the target, must lie within the
    cap of ``axis`` (J, 3) and half-angle arccos ``cos_half`` (J,); for a backward walk
    ending on the junction (the knee, or the end of a committed prefix) it is, seen
    forward, the first planned step, so it must also lie within the first point's range
    about ``junction_axis`` (+X, the straight feed; ``cos_junction`` (J,), -inf without
    one).
    """
    remaining = norms(delta)
    close = remaining < 1e-12
    safe = np.where(close, 1.0, remaining)
    final_in = close | (np.einsum('jk,jk->j', delta / safe[:, None], axis) >= cos_half - 1e-9)
    return final_in & junction_in_range(-along(delta, junction_axis), remaining, cos_junction)


def exact_first_direction(first_axis: np.ndarray) -> np.ndarray:
    """Return the unit direction of an exact first step (``first_direction_mode``)."""
    axis = np.asarray(first_axis, float)
    return axis / np.linalg.norm(axis)


def closing_masks(point: np.ndarray, candidates: np.ndarray, target: np.ndarray,
                  reach: np.ndarray, cos_half: np.ndarray,
                  cos_junction: np.ndarray,
                  junction_axis: np.ndarray = FEED_AXIS) -> np.ndarray:
    """
    Return which candidates let the next step close on the target in range, (R, M).

    For the end game: from candidate q (reached from ``point``), the target must be within
    ``reach``, the closing segment within arccos ``cos_half`` of the step point -> q, and
    for backward walks the junction within the first point's range about ``junction_axis``
    (``cos_junction``, -inf without one). ``point``, ``target`` (R, 3); ``candidates``
    (R, M, 3); the others (R,).
    """
    heading = candidates - point[:, None, :]
    heading /= norms(heading)[:, :, None]
    delta = target[:, None, :] - candidates
    dist = norms(delta)
    safe = np.maximum(dist, 1e-12)
    close = dist < 1e-9
    ok = dist <= reach[:, None]
    ok &= (np.einsum('jmk,jmk->jm', delta, heading) / safe >= cos_half[:, None] - 1e-9) | close
    junction = close | (-along(delta, junction_axis) / safe >= cos_junction[:, None] - 1e-9)
    return ok & junction


def equal_steps(n: float, psi_max: float, link_length: float,
                first_axis: Optional[np.ndarray]):
    """
    Return (l_n, gamma_n, first axis, first half-angle) of an ES walk (Eq. 10-14).

    The first selection surface is the cap of 2 psi_max / (n + 1) about ``first_axis``
    (ES1, ES2) or the whole sphere (``first_axis`` None: ES3).
    """
    length = float(selection.small_link_length(n, psi_max, link_length))
    gamma = float(selection.small_link_angle(n, psi_max))
    if first_axis is None:
        return length, gamma, np.array([0.0, 0.0, 1.0]), math.pi
    return length, gamma, np.asarray(first_axis, float), \
        float(selection.first_point_angle(n, psi_max))


def walk_setup(problem: PlanningProblem, variant: str, n: float):
    """
    Return (origin, target, first_axis, exact_first, cos_junction, forward) of a walk.

    ``cos_junction`` is the cosine of the first point's half-angle for backward walks that
    end on the junction (-inf otherwise); ``first_axis`` is None for a free first direction
    (ES3, VS3). Forward walks start on the junction (the knee, or the end of a committed
    prefix) with their first cap about its direction; backward walks end on it, always
    with a committed prefix (``backward_target`` is the paper problem's choice).
    """
    cfg = problem.config
    forward = variant.endswith('1')
    origin = problem.junction if forward else np.asarray(problem.goal, float)
    to_junction = problem.committed is not None or cfg.readings.backward_target == 'knee'
    if forward:
        target = np.asarray(problem.goal, float)
    else:
        target = problem.junction if to_junction else np.asarray(problem.start, float)
    cos_junction = -math.inf
    if not forward and to_junction:
        cos_junction = math.cos(float(selection.first_point_angle(
            n, math.radians(cfg.robot.psi_max_deg))))
    if variant.endswith('1'):
        first_axis, exact = problem.junction_direction, False
    elif variant.endswith('2'):
        if problem.goal_direction is not None:
            # The goal pose's x axis is the approach direction; planning runs backward.
            first_axis = -np.asarray(problem.goal_direction, float)
        else:
            first_axis = np.asarray(cfg.readings.first_direction, float)
        exact = cfg.readings.first_direction_mode == 'exact'
    else:
        first_axis, exact = None, False
    return np.asarray(origin, float), np.asarray(target, float), first_axis, exact, \
        cos_junction, forward


def _norm(vector: np.ndarray) -> float:
    """Return |vector| of a (3,) array: ``np.linalg.norm``'s value (sqrt of the dot), sooner."""
    return math.sqrt(vector.dot(vector))


class Walk:
    """
    Point-by-point greedy search from an origin toward an attraction point.

    The subclasses give the step (:meth:`step`) and its state; :meth:`walk_steps` is the
    loop with the end tests (module docstring).
    """

    def __init__(self, problem: PlanningProblem, origin: np.ndarray, target: np.ndarray,
                 cancel: Optional[CancelCallback], cos_junction: float = -math.inf) -> None:
        cfg = problem.config
        self.problem = problem
        self.cfg = cfg
        self.scene = problem.scene
        self.origin = np.asarray(origin, float)
        self.target = np.asarray(target, float)
        self.cancel = cancel
        self.psi_max = math.radians(cfg.robot.psi_max_deg)
        self.turning = turning_radius(cfg.robot.link_length, self.psi_max)
        # -inf, or for backward walks ending on the junction the first point's range there,
        # about the junction's direction.
        self.cos_junction = cos_junction
        self.junction_axis = problem.junction_direction
        # With a committed prefix the closing onto the junction must be in range.
        self.strict_junction = problem.committed is not None and cos_junction > -math.inf
        self.field = PotentialField(problem.scene, self.target, cfg.readings.aim_distance,
                                    cfg.readings.potential_join)
        self.points: List[np.ndarray] = [self.origin.copy()]
        self.status = PlanStatus.SUCCEEDED
        self.reason = ''
        self.steps = 0
        self.final_ok = True
        self.chosen_n: List[float] = []
        # AUTO's early stop (mpemda_ros.bounds.CompletionBound): set by a batch.
        self.bound = None
        self.pruned = False
        self.min_d_obs = math.inf        # smallest d_obs at the chosen points
        self.alone = False
        # A lower bound of max psi (deg) from the vertex events fixed so far (set by the
        # VS batch, see VariableStepBatch.raise_psi_low), the points it has looked at and,
        # for forward walks, the next vertex to try.
        self.psi_low = 0.0
        self.events_seen = 0
        self.next_event = 0

    def run(self, first_axis: Optional[np.ndarray], exact_first: bool = False) -> None:
        """Walk until the target is within one step, or fail with a status."""
        self.alone = True       # its requests are answered by its own field (not a batch)
        serve(self.walk_steps(first_axis, exact_first),
              lambda points, rows: self.field.evaluate(points), self.scene.distance)

    def walk_steps(self, first_axis: Optional[np.ndarray], exact_first: bool = False):
        """Run the walk as a search generator (:func:`.search.serve`; :meth:`run`)."""
        cfg = self.cfg
        point = self.origin
        state = self.initial_state(first_axis)
        best_distance = _norm(self.target - point)
        since_progress = 0
        allowed = patience(self.turning, self.min_length())
        near = near_radius(self.turning)
        turned_near = 0.0         # heading change accumulated near the target
        heading = None
        travelled = 0.0
        budget = length_budget(self.problem, self.target - self.origin)
        if exact_first and first_axis is not None:
            axis = exact_first_direction(first_axis)
            length = self.first_length()
            nxt = point + length * axis
            self.points.append(nxt)
            state = self.after_exact_first(axis)
            point = nxt
            heading = axis
            travelled += length
            self.steps += 1
        while True:
            if self.cancel is not None and self.cancel():
                self.status, self.reason = PlanStatus.CANCELLED, CANCELLED
                return
            remaining = _norm(self.target - point)
            if within_reach(remaining, self.reach(state)):
                closing_ok = self.closing_in_range(point, state)
                if (cfg.readings.final_connection == 'paper' and self.junction_met(point)) or \
                        closing_ok:
                    self.final_ok = closing_ok
                    self.points.append(self.target.copy())
                    return
            if self.steps >= cfg.search.max_steps:
                self.status = PlanStatus.NO_PATH
                self.reason = STEP_CAP % (cfg.search.max_steps, remaining)
                return
            if over_budget(travelled, remaining, budget):
                self.status = PlanStatus.NO_PATH
                self.reason = OVER_BUDGET % (budget, travelled, remaining)
                return
            if self.bound is not None and self.bound.hopeless_one(
                    travelled, float(remaining), self.min_d_obs, self.psi_low):
                self.status, self.pruned = PlanStatus.NO_PATH, True
                self.reason = self.bound.reason(self.steps, travelled, remaining,
                                                self.min_d_obs, self.psi_low)
                return
            choice, state = yield from self.step(point, state)
            if choice is None:
                self.status = PlanStatus.NO_PATH
                self.reason = NO_RANGE % (self.steps + 1)
                return
            self.steps += 1
            self.min_d_obs = min(self.min_d_obs, float(choice.d_obs))
            if collides(choice.d_obs):
                self.points.append(choice.point)
                self.status = PlanStatus.COLLISION
                self.reason = COLLIDING % self.steps
                return
            step_vector = choice.point - point
            step_length = _norm(step_vector)
            travelled += step_length
            new_heading = step_vector / max(step_length, 1e-12)
            distance = _norm(self.target - choice.point)
            if heading is not None and near_target(distance, near):
                turned_near += turn_angle(float(new_heading @ heading))
            heading = new_heading
            point = choice.point
            self.points.append(point)
            if circled(turned_near):
                self.status = PlanStatus.ORBITING
                self.reason = CIRCLED % (near, distance)
                return
            if progressed(distance, best_distance):
                best_distance = distance
                since_progress = 0
            else:
                since_progress += 1
            if since_progress > allowed:
                self.status = PlanStatus.ORBITING if near_target(best_distance, near) else \
                    PlanStatus.LOCAL_MINIMUM
                self.reason = STALLED[self.status] % (since_progress, distance)
                return

    def closing_in_range(self, point: np.ndarray, state) -> bool:
        """
        Return whether the closing segment to the target lies in its ranges.

        :func:`closing_in_range` for the cap after ``state`` (:meth:`final_cap`).
        """
        axis, half_angle = self.final_cap(state)
        return bool(closing_in_range((self.target - point)[None], axis[None],
                                     np.array([math.cos(half_angle)]),
                                     np.array([self.cos_junction]), self.junction_axis)[0])

    def junction_met(self, point: np.ndarray) -> bool:
        """
        Return whether a closing from ``point`` meets the junction in range.

        True unless the walk is a backward one with a committed prefix; then the closing
        segment, seen forward the first planned step, must lie in the first point's range
        about the junction direction (for every ``final_connection``).
        """
        if not self.strict_junction:
            return True
        delta = self.target - point
        return bool(junction_in_range(-float(along(delta, self.junction_axis)), _norm(delta),
                                      self.cos_junction))


class EqualStepWalk(Walk):
    """
    MPE-MDA-ES (Eq. 10-14) walked alone: :meth:`Walk.walk_steps` with the ES step.

    Constant step l_n and turn gamma_n = psi_max / n; the first selection surface is the
    cap of 2 psi_max / (n + 1) about the first axis (ES1, ES2), the whole sphere (ES3), or
    ES2's exact first step. The state is (cap axis, past the first surface). A step is
    :func:`.search.search_caps_steps` on the walk's one cap.
    """

    def __init__(self, problem, origin, target, cancel, n: float,
                 first_axis: Optional[np.ndarray], cos_junction: float = -math.inf) -> None:
        super().__init__(problem, origin, target, cancel, cos_junction)
        cfg = self.cfg
        self.n = float(n)
        self.length, self.gamma, self.first_axis, self.first_half = equal_steps(
            n, self.psi_max, cfg.robot.link_length, first_axis)
        # The first surface's and the later surfaces' (candidates, patches, cos limit), as
        # rows of shape (1, ...).
        self._surfaces = [surfaces([half], int(cfg.search.candidates))
                          for half in (self.first_half, self.gamma)]
        self._length = np.array([self.length])
        self.speculate = self._surfaces[0][1].shape[1] <= SPECULATE_PATCHES
        # The largest request of search_alone: the grid, the patch, or the samples of the
        # segments to the refined and the grid choice.
        self._request_points = max(max(local.shape[1], patch.shape[1], 2 * SEGMENT_SAMPLES)
                                   for local, patch, _ in self._surfaces)
        self._fused = None      # (compiled functions, tables) once loaded (search_alone)

    def initial_state(self, first_axis):
        """Return the state (cap axis, past the first surface) before the first point."""
        return (self.first_axis, False)

    def after_exact_first(self, axis):
        """Return the state after ES2's exact first step along ``axis``."""
        return (axis, True)

    def first_length(self) -> float:
        """Return the first step's length l_n."""
        return self.length

    def min_length(self) -> float:
        """Return the step length l_n."""
        return self.length

    def reach(self, state) -> float:
        """Return the termination distance: one step."""
        return self.length

    def final_cap(self, state):
        """Return the cap the closing segment must lie in: the next step's."""
        return state[0], self.gamma if state[1] else self.first_half

    def step(self, point, state):
        """Take one ES step; a search generator (:func:`.search.serve`) -> (choice, state)."""
        axis, started = state
        local, patch, cos_limit = self._surfaces[started]
        prefer = None
        if self.cfg.readings.final_connection == 'endgame' and \
                in_endgame(_norm(self.target - point), self.length):
            prefer = (np.zeros(1, int), lambda rows, candidates: closing_masks(
                point[None], candidates, self.target[None], self._length,
                np.array([math.cos(self.gamma)]), np.array([self.cos_junction]),
                self.junction_axis))
        choice = None
        if prefer is None and self.alone:
            # Its field is the scene's: the search with its requests in one compiled call.
            if self._fused is None:
                self._fused = self.field.compiled_tables(self._request_points)
            if self._fused is not None:
                choice = search_alone(self.cfg.robot.clearance, point[None], axis[None],
                                      self._length, local, patch, cos_limit, *self._fused)
        if choice is None:
            found = yield from search_caps_steps(self.cfg.robot.clearance, point[None],
                                                 axis[None], self._length, local, patch,
                                                 cos_limit, prefer, self.speculate)
            choice = Choice(found[0][0], found[1][0], float(found[2][0]), float(found[3][0]),
                            None, bool(found[4][0]))
        self.chosen_n.append(self.n)
        return choice, (choice.direction, True)


class VariableStepWalk(Walk):
    """
    MPE-MDA-VS: n_{w+1} chosen per step from ``vs_n_set`` with Eq. 15-17 (look-ahead).

    ``first_n`` (the planner's ``n``) is n_1, the small-link count of the first step, from
    which the recursion of Eq. 17 starts; None lets the first step choose from the set too.
    The state is (axis, n_w, gamma_{n_w}, first). The selection rule is ``vs_rule``
    (:mod:`mpemda_ros.planners.mpemda`).
    """

    def __init__(self, problem, origin, target, cancel, first_n: Optional[float] = None,
                 cos_junction: float = -math.inf) -> None:
        super().__init__(problem, origin, target, cancel, cos_junction)
        self.n_set = np.array(sorted({float(v) for v in self.cfg.search.vs_n_set}))
        self.first_n = first_n
        self.n = first_n
        self._lengths = {}
        self._min_length = None
        self._admissible = {}
        self._stacks = {}
        # (point, E there) of the last choice: the next step starts from it and need not
        # evaluate E again (one distance round fewer per step).
        self._known_energy = None
        # Segment checks with the patches (search_caps_steps): for a walk run alone; a
        # batch of walks shares its distance calls anyway (VariableStepBatch).
        self.speculate = True

    def length_of(self, n: float) -> float:
        """Return l_n (Eq. 14), cached."""
        if n not in self._lengths:
            self._lengths[n] = float(selection.small_link_length(n, self.psi_max,
                                                                 self.cfg.robot.link_length))
        return self._lengths[n]

    def initial_state(self, first_axis):
        """Return the state before the first point: as after n_w = 1 (no small link)."""
        axis = None if first_axis is None else np.asarray(first_axis, float)
        return (axis, 1.0, 0.0, True)

    def after_exact_first(self, axis):
        """Return the state after a first step of n_1 taken exactly along ``axis``."""
        n = self.first_n if self.first_n is not None else float(self.n_set[0])
        return (axis, n, float(selection.first_point_angle(n, self.psi_max)), False)

    def first_length(self) -> float:
        """Return the first step's length."""
        return self.length_of(self.first_n if self.first_n is not None else
                              float(self.n_set[0]))

    def min_length(self) -> float:
        """Return the shortest step length of the set (cached)."""
        if self._min_length is None:
            self._min_length = min(self.length_of(float(n)) for n in self.n_set)
        return self._min_length

    def caps(self, state) -> List[Cap]:
        """Return the admissible selection surfaces after ``state`` (Eq. 17)."""
        axis, n_prev, gamma_prev, first = state
        key = (n_prev, gamma_prev, first)
        admissible = self._admissible.get(key)
        if admissible is None:
            # (n, gamma_n, l_n) of the admissible n_{w+1}: they depend on (n_w, gamma_w)
            # only, which repeat (a walk asks them several times per step).
            n_values = self.n_set
            if first and self.first_n is not None:
                n_values = np.array([self.first_n])
            gammas = selection.variable_step_angle(n_prev, gamma_prev, n_values, self.psi_max)
            admissible = [(float(n), float(gamma), self.length_of(float(n)))
                          for n, gamma in zip(n_values, np.atleast_1d(gammas))
                          if gamma > 1e-6]
            self._admissible[key] = admissible
        if axis is None:
            return [Cap(np.array([0.0, 0.0, 1.0]), math.pi, length, n, gamma)
                    for n, gamma, length in admissible]
        return [Cap(axis, gamma, length, n, gamma) for n, gamma, length in admissible]

    def reach(self, state) -> float:
        """
        Return the termination distance: the longest admissible step (Section III).

        (The shortest one would make the walk overshoot a target that lies between the two.)
        """
        caps = self.caps(state)
        return max(c.length for c in caps) if caps else self.min_length()

    def final_cap(self, state):
        """Return the widest admissible cap for the closing segment (any: the whole sphere)."""
        caps = self.caps(state)
        if not caps or state[0] is None:
            return np.zeros(3), math.pi
        return state[0], max(c.half_angle for c in caps)

    def next_state(self, choice: Choice, cap: Cap):
        """Return the state after stepping on ``cap`` to ``choice``."""
        return (choice.direction, float(cap.n), float(cap.gamma), False)

    def step(self, point, state):
        """
        Choose n_{w+1} by ``config.readings.vs_rule``, then step.

        A search generator (:func:`.search.serve`) returning (choice or None, next state).
        """
        caps = self.caps(state)
        if not caps:
            return None, state
        rule = self.cfg.readings.vs_rule
        longest = max(c.length for c in caps)
        remaining = float(np.linalg.norm(self.target - point))
        closing = self.cfg.readings.final_connection == 'endgame' and \
            in_endgame(remaining, longest)
        near = remaining <= LOOKAHEAD_HORIZON * longest
        if (rule == 'greedy' or (rule == 'lookahead' and near)) and not closing:
            # The paper's literal rule: minimum E over the union of the caps.
            found = yield from self._search(point, caps, None, union=True)
            choice = Choice(found[0][0], found[1][0], float(found[2][0]), float(found[3][0]),
                            caps[int(found[5][0])], bool(found[4][0]))
            next_state = self.next_state(choice, choice.cap)
            self.chosen_n.append(next_state[1])
            self._known_energy = (choice.point, float(choice.energy))
            return choice, next_state
        known = self._known_energy
        if known is not None and known[0] is point:
            energy_here = known[1]      # E of the point chosen by the previous step
        else:
            energy_here = yield 'eval', point[None, :], None
            energy_here = float(energy_here[0][0])
        choices, hits = yield from self._search_each(point, caps, closing)
        aheads = [None] * len(caps)
        if rule == 'lookahead':
            aheads = yield from self._look_ahead([None if hit else choice
                                                  for choice, hit in zip(choices, hits)])
        best, best_rate = None, -np.inf
        for cap, choice, hit, ahead in zip(caps, choices, hits, aheads):
            next_state = self.next_state(choice, cap)
            if hit:
                # This step sets up an in-range closing: the first such cap (in the order
                # of the set) wins over any score.
                if best_rate != np.inf:
                    best_rate, best = np.inf, (choice, next_state)
                continue
            if rule == 'lookahead':
                if ahead is None:
                    continue
                free = choice.free and ahead[2]
                rate = (energy_here - ahead[0]) / (cap.length + ahead[1])
            else:
                free = choice.free
                rate = (energy_here - choice.energy) / cap.length
            rate -= 0.0 if free else 1e6
            if rate > best_rate:
                best_rate, best = rate, (choice, next_state)
        if best is None:
            return None, state
        self.chosen_n.append(best[1][1])
        self._known_energy = (best[0].point, float(best[0].energy))
        return best

    def _search_each(self, point: np.ndarray, caps: List[Cap], closing: bool):
        """
        Return each cap's own search (one request) and whether it sets up a closing.

        The closing flag is the end game's in-range test of the choice. A search generator
        (:func:`.search.serve`).
        """
        size = len(caps)
        preferences = [self._closing_preference(cap) if closing else None for cap in caps]
        prefer = None
        with_pref = np.array([k for k, p in enumerate(preferences) if p is not None], int)
        if len(with_pref):
            reach = np.array([preferences[k][0] for k in with_pref])
            cos_half = np.array([math.cos(preferences[k][1]) for k in with_pref])
            lookup = np.full(size, -1)
            lookup[with_pref] = np.arange(len(with_pref))

            def mask(rows, candidates):
                return self._closing_masks(point, candidates, reach[lookup[rows]],
                                           cos_half[lookup[rows]])
            prefer = (with_pref, mask)
        found = yield from self._search(point, caps, prefer)
        hits = np.zeros(size, bool)
        if prefer is not None:
            rows = with_pref[found[4][with_pref]]
            if len(rows):
                hits[rows] = prefer[1](rows, found[0][rows][:, None, :])[:, 0]
        choices = [Choice(found[0][k], found[1][k], float(found[2][k]), float(found[3][k]),
                          cap, bool(found[4][k])) for k, cap in enumerate(caps)]
        return choices, hits.tolist()

    def _search(self, point: np.ndarray, caps: List[Cap], prefer, union: bool = False):
        """
        Return :func:`.search.search_caps_steps` on ``caps`` from ``point``.

        One request for the search of each cap alone: a batch runs those of all its walks
        as one. A search generator (:func:`.search.serve`).
        """
        halves = tuple(cap.half_angle for cap in caps)
        stacks = self._stacks.get(halves)
        if stacks is None:
            # The candidate and patch directions of these caps about +Z (read-only, reused
            # by every step with the same half-angles).
            stacks = surfaces(halves, self.cfg.search.candidates)
            self._stacks[halves] = stacks
        search = (self.cfg.robot.clearance, np.tile(point, (len(caps), 1)),
                  np.array([cap.axis for cap in caps], float),
                  np.array([cap.length for cap in caps]), stacks[0], stacks[1], stacks[2],
                  prefer, self.speculate, union)
        if union:
            # A union search runs inline, its requests answered with the walk's others:
            # the batch's rounds, hence the order in which walks end, stay as they were.
            return (yield from search_caps_steps(*search))
        return (yield 'search', search, None)

    def _closing_masks(self, point, candidates, reach, cos_half):
        """Return :func:`closing_masks` for candidate sets (R, M, 3) from ``point``."""
        size = len(candidates)
        return closing_masks(np.tile(point, (size, 1)), candidates,
                             np.tile(self.target, (size, 1)), reach, cos_half,
                             np.full(size, self.cos_junction), self.junction_axis)

    def _look_ahead(self, choices: List[Optional[Choice]]):
        """
        Return, per choice, (E, step length, free) of the best next step (or None).

        That is the grid of the caps after the choice (:data:`LOOKAHEAD_CANDIDATES` per
        cap, without refinement or segment checks), all choices in one request
        (:func:`.search.ahead_steps`). A search generator (:func:`.search.serve`).
        """
        sets, owners, lengths = [], [], []
        for k, choice in enumerate(choices):
            if choice is None:
                continue
            for cap in self.caps(self.next_state(choice, choice.cap)):
                sets.append((choice.point, cap.axis, cap.half_angle))
                owners.append(k)
                lengths.append(cap.length)
        aheads = [None] * len(choices)
        if not sets:
            return aheads
        halves = tuple(half for _, _, half in sets)
        local = self._stacks.get(('ahead',) + halves)
        if local is None:
            local = np.array([selection.cap_local(half, LOOKAHEAD_CANDIDATES)
                              for half in halves])
            self._stacks[('ahead',) + halves] = local
        # One request: a batch runs the look-aheads of all its walks as one.
        return (yield 'ahead', (np.array([origin for origin, _, _ in sets]),
                                np.array([axis for _, axis, _ in sets]), local,
                                np.array(lengths), np.array(owners), len(choices),
                                self.cfg.robot.clearance), None)

    def _closing_preference(self, cap: Cap):
        """
        Return (reach, half-angle) of the end-game preference for steps on ``cap``.

        None when no cap follows it.
        """
        after = self.caps((cap.axis, float(cap.n), float(cap.gamma), False))
        if not after:
            return None
        return max(c.length for c in after), max(c.half_angle for c in after)


def run_walk(problem: PlanningProblem, variant: str, n: float,
             cancel: Optional[CancelCallback]) -> Tuple[Walk, bool]:
    """Run the walk of one (variant, n) alone; return it and whether it plans forward."""
    origin, target, first_axis, exact, cos_junction, forward = walk_setup(problem, variant, n)
    if variant.startswith('ES'):
        walk = EqualStepWalk(problem, origin, target, cancel, n, first_axis, cos_junction)
    else:
        walk = VariableStepWalk(problem, origin, target, cancel, n, cos_junction)
    walk.run(first_axis, exact_first=exact)
    return walk, forward
