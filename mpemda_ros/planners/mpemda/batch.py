"""
The batched execution: many walks of the rule of :mod:`.walk` at once.

An optimization of the same rule, tested equal to the walks run alone
(test/test_batched_walks.py): the walks of a batch share their ``scene.distance`` calls,
whose fixed cost dominates the small candidate sets of a step.

* :class:`EqualStepBatch`: the ES walks in lock-step, their state in arrays over a
  leading walk axis; each lock-step step applies the end tests of :mod:`.walk` (its rule
  functions, on arrays) and searches the caps of every active walk as one
  :func:`.search.search_caps_steps`.
* :class:`VariableStepBatch`: the VS walks in rounds; each walk runs its own code
  (:meth:`.walk.Walk.walk_steps` as a search generator), and a round answers the pending
  requests of all walks together.

With a bound (:class:`mpemda_ros.bounds.CompletionBound`, AUTO's early stop) both
batches end a walk before its next step once no completion of it can score a J above the
best J found so far; for that they raise each walk's lower bound of max psi from the
vertex events its steps fix (:func:`vertex_deflections`).
"""

import math
from typing import Optional, Sequence, Tuple

from mpemda_ros import sweep
from mpemda_ros.evaluation import junction_in_range
from mpemda_ros.planners.mpemda.field import energy_of, energy_rows
from mpemda_ros.planners.mpemda.search import (
    advance, ahead_steps, norms, search_caps_steps, serve, SPECULATE_PATCHES, surfaces)
from mpemda_ros.planners.mpemda.walk import (
    along, CANCELLED, CIRCLED, circled, closing_in_range, closing_masks, collides, COLLIDING,
    equal_steps, exact_first_direction, in_endgame, length_budget, near_radius, near_target,
    OVER_BUDGET, over_budget, patience, progressed, STALLED, STEP_CAP, turn_angle,
    turning_radius, VariableStepWalk, walk_setup, within_reach)
from mpemda_ros.problem import CancelCallback, PlanningProblem, PlanStatus
import numpy as np

#: The vertex-event deflection a walk has fixed, minus this, bounds its max psi from below
#: (degrees; covers the rounding between it and the evaluation's sweep).
PSI_LOW_MARGIN_DEG = 1e-6


class WalkOutcome:
    """What a finished walk reports: its discrete points, status and closing flags."""

    __slots__ = ('points', 'status', 'reason', 'steps', 'final_ok', 'chosen_n', 'psi_max',
                 'pruned')

    def __init__(self, points, status, reason, steps, final_ok, chosen_n, psi_max,
                 pruned=False) -> None:
        self.points = points
        self.pruned = pruned
        self.status = status
        self.reason = reason
        self.steps = steps
        self.final_ok = final_ok
        self.chosen_n = chosen_n
        self.psi_max = psi_max


def vertex_deflections(polylines: np.ndarray, vertex: np.ndarray, direction: np.ndarray,
                       last: np.ndarray, link_length: float) -> np.ndarray:
    """
    Return the deflection of the chord pair from a vertex of each polyline (degrees).

    The chords are those of the follow-the-leader motion (:mod:`mpemda_ros.sweep`): from
    the vertex p, C1 = [p, n1] with n1 where the polyline, walked in ``direction``, first
    leaves the ball of radius L about p, and C2 = [n1, n2] likewise from n1; the result is
    the angle between them, the deflection of the joint at n1 when a joint is at p. The
    sweep of the evaluation samples it at every vertex of the path (an event), so for a
    walk it is a lower bound of the max psi of every completion once the pair lies within
    the planned part (:class:`mpemda_ros.bounds.CompletionBound`).

    Parameters
    ----------
    polylines : ndarray, shape (R, K, 3)
        One polyline per row (its points in walk order).
    vertex, direction, last : ndarray of int, shape (R,)
        The vertex index, +1 or -1 (the goal's side), and the last index the pair may
        reach (inclusive).
    link_length : float
        L.

    Returns
    -------
    ndarray, shape (R,)
        The deflection in degrees; nan where the pair does not fit before ``last``.

    """
    rows = np.arange(len(polylines))
    l2 = link_length * link_length
    start = polylines[rows, vertex]
    center = start
    fits = np.ones(len(rows), bool)
    m = vertex + direction
    exits = []
    for _ in range(2):
        # The first vertex at distance >= L from the centre; the exit is on the segment
        # that ends there (its start is inside the ball), at the larger root.
        while True:
            fits &= (m - last) * direction <= 0
            probe = polylines[rows, np.where(fits, m, vertex)] - center
            inside = fits & (np.einsum('rk,rk->r', probe, probe) < l2)
            if not np.count_nonzero(inside):
                break
            m = m + direction * inside
        a = polylines[rows, np.where(fits, m - direction, vertex)]
        segment = polylines[rows, np.where(fits, m, vertex)] - a
        length = np.sqrt(np.einsum('rk,rk->r', segment, segment))
        unit = segment / np.where(length > 0.0, length, 1.0)[:, None]
        w = a - center
        b = np.einsum('rk,rk->r', unit, w)
        c = np.einsum('rk,rk->r', w, w) - l2
        t = np.clip(np.sqrt(np.maximum(b * b - c, 0.0)) - b, 0.0, length)
        center = a + t[:, None] * unit
        exits.append(center)
    # The sweep's own angle of two chords (its columns are the chords' components).
    angle = np.degrees(sweep._angle((exits[0] - start).T, (exits[1] - exits[0]).T))
    return np.where(fits, angle, np.nan)


def fixed_vertex_events(polylines: np.ndarray, counts: np.ndarray, forward: np.ndarray,
                        next_event: np.ndarray, link_length: float) -> np.ndarray:
    """
    Return the vertex event each walk's last step fixed, as a psi lower bound (deg).

    Backward walks: the pair from the point just chosen toward the goal (all of it is
    planned). Forward walks: the pair from the vertex ``next_event``, once it ends before
    the point just chosen (the caller then moves on to the next vertex).

    Parameters
    ----------
    polylines : ndarray, shape (R, K, 3)
        Each walk's points in walk order (``counts`` (R,) of them).
    counts : ndarray of int, shape (R,)
        Number of points of each walk in ``polylines`` (the rows after them are padding).
    forward, next_event : ndarray, shape (R,)
        Planning direction and, for forward walks, the next vertex to try.
    link_length : float
        L.

    Returns
    -------
    ndarray, shape (R,)
        :func:`vertex_deflections` minus :data:`PSI_LOW_MARGIN_DEG` (the evaluation's sweep
        computes the same deflection on the whole path: the margin covers the rounding);
        nan where no pair was fixed.

    """
    last = counts - 1
    vertex = np.where(forward, next_event, last)
    tried = np.where(forward, vertex < last, vertex >= 1)
    psi = np.full(len(counts), np.nan)
    if np.count_nonzero(tried):
        ahead = forward[tried]
        psi[tried] = vertex_deflections(polylines[tried], vertex[tried],
                                        np.where(ahead, 1, -1),
                                        np.where(ahead, last[tried], 0),
                                        link_length) - PSI_LOW_MARGIN_DEG
    return psi


class EqualStepBatch:
    """
    MPE-MDA-ES walks (Eq. 10-14) run in lock-step, vectorized over the walks.

    Each walk is one (variant, n) of ES1-3, the :class:`.walk.EqualStepWalk` of that spec:
    the same constants (:func:`.walk.equal_steps`), the same end tests in the same order
    (the rule functions of :mod:`.walk`, on arrays over the walks) and the same search of a
    step, one row of :func:`.search.search_caps_steps` per walk. One lock-step step
    evaluates the candidates of every active walk in one ``scene.distance`` call, then the
    refinement patches in one, then the segment checks in one (plus one per fallback
    round, rare). ``cancel`` is checked once per lock-step step and stops every unfinished
    walk with CANCELLED. With a ``bound`` (:class:`mpemda_ros.bounds.CompletionBound`),
    walks that cannot beat its ``best_J`` any more are abandoned (NO_PATH, ``pruned``)
    before their next step.
    """

    def __init__(self, problem: PlanningProblem, specs: Sequence[Tuple[str, float]],
                 cancel: Optional[CancelCallback], bound=None) -> None:
        cfg = problem.config
        self.problem, self.cfg, self.scene, self.cancel = problem, cfg, problem.scene, cancel
        self.bound = bound
        self.psi_max = psi_max = math.radians(cfg.robot.psi_max_deg)
        count = int(cfg.search.candidates)
        turning = turning_radius(cfg.robot.link_length, psi_max)
        self.near_radius = near_radius(turning)
        size = len(specs)
        self.size = size
        origin, target, axis0 = np.zeros((size, 3)), np.zeros((size, 3)), np.zeros((size, 3))
        halves = [[], []]
        names = ('length', 'budget', 'cos_gamma', 'cos_first', 'cos_junction',
                 'best_distance')
        values = {name: np.zeros(size) for name in names}
        self.patience = np.zeros(size, int)
        self.n = np.zeros(size)
        exact_axes = {}
        # The per-walk constants, computed as the walk alone does.
        self.forward = np.zeros(size, bool)
        for w, (variant, n) in enumerate(specs):
            o, t, first_axis, exact, cos_junction, forward = walk_setup(problem, variant, n)
            origin[w], target[w], self.forward[w] = o, t, forward
            length, gamma, axis0[w], half0 = equal_steps(n, psi_max, cfg.robot.link_length,
                                                         first_axis)
            if exact and first_axis is not None:
                exact_axes[w] = exact_first_direction(first_axis)
            halves[0].append(half0)
            halves[1].append(gamma)
            self.n[w] = n
            values['length'][w] = length
            values['cos_gamma'][w] = math.cos(gamma)
            values['cos_first'][w] = math.cos(half0)
            values['cos_junction'][w] = cos_junction
            values['best_distance'][w] = np.linalg.norm(t - o)
            values['budget'][w] = length_budget(problem, t - o)
            self.patience[w] = patience(turning, length)
        for name in names:
            setattr(self, name, values[name])
        self.origin, self.target = origin, target
        self.junction_axis = problem.junction_direction
        self.strict_junction = problem.committed is not None
        # Row w: walk w's first surface, row size + w: its later ones (gathered per step).
        self.local, self.patches, self.cos_limit = surfaces(halves[0] + halves[1], count)
        # Walk state.
        self.point = origin.copy()
        self.axis = axis0
        self.started = np.zeros(size, bool)      # past the first selection surface
        self.heading = np.zeros((size, 3))
        self.has_heading = np.zeros(size, bool)
        self.travelled = np.zeros(size)
        self.turned = np.zeros(size)
        self.since = np.zeros(size, int)
        self.steps = np.zeros(size, int)
        self.chosen = np.zeros(size, int)
        self.final_ok = np.ones(size, bool)
        self.min_d_obs = np.full(size, np.inf)       # smallest d_obs at the chosen points
        self.pruned = np.zeros(size, bool)
        # For the bound: a lower bound of max psi (deg) from the vertex events fixed so far
        # and, for forward walks, the next vertex to try (fixed_vertex_events).
        self.psi_low = np.zeros(size)
        self.next_event = np.zeros(size, int)
        self.active = np.ones(size, bool)
        self.status = [PlanStatus.SUCCEEDED] * size
        self.reason = [''] * size
        self._buffer = np.zeros((size, min(cfg.search.max_steps + 3, 64), 3))
        self._count = np.zeros(size, int)
        self._append(np.arange(size), origin)
        for w, axis in exact_axes.items():
            nxt = self.point[w] + self.length[w] * axis
            self._append(np.array([w]), nxt[None, :])
            self.point[w], self.axis[w], self.heading[w] = nxt, axis, axis
            self.started[w] = self.has_heading[w] = True
            self.travelled[w] += self.length[w]
            self.steps[w] += 1

    def _append(self, walks: np.ndarray, points: np.ndarray) -> None:
        """Append one discrete point to each of ``walks``."""
        need = int(self._count[walks].max()) + 1 if len(walks) else 0
        if need > self._buffer.shape[1]:
            grown = np.zeros((self.size, max(need, 2 * self._buffer.shape[1]), 3))
            grown[:, :self._buffer.shape[1]] = self._buffer
            self._buffer = grown
        self._buffer[walks, self._count[walks]] = points
        self._count[walks] += 1

    def _stop(self, walks: np.ndarray, status: PlanStatus, reasons) -> None:
        """End ``walks`` with ``status`` and one reason per walk."""
        self.active[walks] = False
        for w, reason in zip(walks.tolist(), reasons):
            self.status[w], self.reason[w] = status, reason

    def _evaluate(self, points: np.ndarray, walks: np.ndarray):
        """Return (E, d_obs), shape (J, M), for points (J, M, 3) of ``walks`` (one call)."""
        return energy_rows(self.scene, points, self.target[walks], self.cfg.readings.aim_distance,
                           self.cfg.readings.potential_join)

    def run(self, on_end=None) -> None:
        """
        Step every walk until it ends (:meth:`.walk.Walk.walk_steps`, in lock-step).

        ``on_end(walks)``, when given, is called after every lock-step step with the walks
        (indices) that ended in it, before the next step (it may raise ``bound.best_J``).
        """
        # The masks of a step are tested with np.count_nonzero, one C call (ndarray.any()
        # goes through a Python wrapper, a few times slower on these small arrays).
        while np.count_nonzero(self.active):
            walks = np.flatnonzero(self.active)
            self._lockstep(walks)
            if on_end is not None:
                ended = walks[~self.active[walks]]
                if len(ended):
                    on_end(ended)

    def _lockstep(self, walks: np.ndarray) -> None:
        """Apply the end tests to the active ``walks``, then step those still active."""
        cfg = self.cfg
        if self.cancel is not None and self.cancel():
            self._stop(walks, PlanStatus.CANCELLED, [CANCELLED] * len(walks))
            return
        delta = self.target[walks] - self.point[walks]
        remaining = norms(delta)
        in_reach = within_reach(remaining, self.length[walks])
        if np.count_nonzero(in_reach):
            cos_half = np.where(self.started[walks], self.cos_gamma[walks],
                                self.cos_first[walks])
            closing_ok = closing_in_range(delta, self.axis[walks], cos_half,
                                          self.cos_junction[walks], self.junction_axis)
            paper = cfg.readings.final_connection == 'paper'
            if paper and self.strict_junction:
                # With a committed prefix a backward walk closes on the junction in range
                # only (Walk.junction_met); the forward walks' cos_junction is -inf.
                paper = junction_in_range(-along(delta, self.junction_axis), remaining,
                                          self.cos_junction[walks])
            done = in_reach & (paper | closing_ok)
            if np.count_nonzero(done):
                ended = walks[done]
                self.final_ok[ended] = closing_ok[done]
                self._append(ended, self.target[ended])
                self._stop(ended, PlanStatus.SUCCEEDED, [''] * len(ended))
        capped = self.active[walks] & (self.steps[walks] >= cfg.search.max_steps)
        if np.count_nonzero(capped):
            self._stop(walks[capped], PlanStatus.NO_PATH, [
                STEP_CAP % (cfg.search.max_steps, r) for r in remaining[capped]])
        over = self.active[walks] & over_budget(self.travelled[walks], remaining,
                                                self.budget[walks])
        if np.count_nonzero(over):
            self._stop(walks[over], PlanStatus.NO_PATH, [
                OVER_BUDGET % (b, t, r) for b, t, r in zip(
                    self.budget[walks[over]], self.travelled[walks[over]], remaining[over])])
        if self.bound is not None:
            live = self.active[walks]
            hopeless = live & self.bound.hopeless(self.travelled[walks], remaining,
                                                  self.min_d_obs[walks], self.psi_low[walks])
            if np.count_nonzero(hopeless):
                ended = walks[hopeless]
                self.pruned[ended] = True
                self._stop(ended, PlanStatus.NO_PATH, [
                    self.bound.reason(*walk) for walk in zip(
                        self.steps[ended], self.travelled[ended], remaining[hopeless],
                        self.min_d_obs[ended], self.psi_low[ended])])
        keep = self.active[walks]
        if np.count_nonzero(keep):
            self._step(walks[keep], remaining[keep])

    def _step(self, walks: np.ndarray, remaining: np.ndarray) -> None:
        """Take one ES step for each of ``walks`` (:meth:`.walk.EqualStepWalk.step`)."""
        point, started = self.point[walks], self.started[walks]
        length = self.length[walks]
        prefer = None
        if self.cfg.readings.final_connection == 'endgame':
            end = np.flatnonzero(in_endgame(remaining, length))
            if len(end):
                prefer = (end, lambda rows, candidates: closing_masks(
                    point[rows], candidates, self.target[walks[rows]], length[rows],
                    self.cos_gamma[walks[rows]], self.cos_junction[walks[rows]],
                    self.junction_axis))
        surface = walks + self.size * started
        choice = serve(search_caps_steps(
            self.cfg.robot.clearance, point, self.axis[walks], length, self.local[surface],
            self.patches[surface], self.cos_limit[surface], prefer,
            len(walks) * self.patches.shape[1] <= SPECULATE_PATCHES),
            lambda points, rows: self._evaluate(points, walks[rows]), self.scene.distance)
        self._advance(walks, point, choice[0], choice[1], choice[3])

    def _advance(self, walks, point, new_point, new_dir, new_dobs) -> None:
        """Record the chosen points and apply the collision, orbit and stall tests."""
        self.steps[walks] += 1
        self.chosen[walks] += 1
        self.min_d_obs[walks] = np.minimum(self.min_d_obs[walks], new_dobs)
        hit = collides(new_dobs)
        if np.count_nonzero(hit):
            self._append(walks[hit], new_point[hit])
            self._stop(walks[hit], PlanStatus.COLLISION, [
                COLLIDING % s for s in self.steps[walks[hit]]])
            keep = ~hit
            walks, point = walks[keep], point[keep]
            new_point, new_dir = new_point[keep], new_dir[keep]
            if not len(walks):
                return
        step_vector = new_point - point
        step_length = norms(step_vector)
        self.travelled[walks] += step_length
        heading = step_vector / np.maximum(step_length, 1e-12)[:, None]
        distance = norms(self.target[walks] - new_point)
        turning = self.has_heading[walks] & near_target(distance, self.near_radius)
        if np.count_nonzero(turning):
            cosine = np.einsum('jk,jk->j', heading[turning], self.heading[walks[turning]])
            self.turned[walks[turning]] += turn_angle(cosine)
        self.heading[walks], self.has_heading[walks] = heading, True
        self.point[walks], self.axis[walks], self.started[walks] = new_point, new_dir, True
        self._append(walks, new_point)
        orbit = circled(self.turned[walks])
        if np.count_nonzero(orbit):
            self._stop(walks[orbit], PlanStatus.ORBITING, [
                CIRCLED % (self.near_radius, d) for d in distance[orbit]])
        if self.bound is not None:
            self.raise_psi_low(walks)
        progress = progressed(distance, self.best_distance[walks])
        self.best_distance[walks[progress]] = distance[progress]
        self.since[walks] = np.where(progress, 0, self.since[walks] + 1)
        stall = self.active[walks] & (self.since[walks] > self.patience[walks])
        if np.count_nonzero(stall):
            near = near_target(self.best_distance[walks], self.near_radius)
            for status, mask in ((PlanStatus.ORBITING, stall & near),
                                 (PlanStatus.LOCAL_MINIMUM, stall & ~near)):
                text = STALLED[status]
                if np.count_nonzero(mask):
                    self._stop(walks[mask], status, [
                        text % (s, d) for s, d in zip(self.since[walks[mask]], distance[mask])])

    def raise_psi_low(self, walks: np.ndarray) -> None:
        """Raise psi_low of ``walks`` by the vertex event their last step fixed."""
        forward = self.forward[walks]
        psi = fixed_vertex_events(self._buffer[walks], self._count[walks], forward,
                                  self.next_event[walks], self.cfg.robot.link_length)
        found = ~np.isnan(psi)
        if np.count_nonzero(found):
            self.psi_low[walks[found]] = np.maximum(self.psi_low[walks[found]], psi[found])
            self.next_event[walks[found & forward]] += 1

    def outcome(self, w: int) -> WalkOutcome:
        """Return the :class:`WalkOutcome` of walk ``w`` (so far, while it is active)."""
        return WalkOutcome(self._buffer[w, :self._count[w]].copy(), self.status[w],
                           self.reason[w], int(self.steps[w]), bool(self.final_ok[w]),
                           [float(self.n[w])] * int(self.chosen[w]), self.psi_max,
                           bool(self.pruned[w]))


class VariableStepBatch:
    """
    MPE-MDA-VS walks run in lockstep: one ``scene.distance`` call per lockstep round.

    Each walk is a :class:`VariableStepWalk` run as a search generator
    (:meth:`.walk.Walk.walk_steps`): its code is the single walk's, so the statuses, reasons,
    steps, chosen n and points are those of the walk run alone. A round answers the
    pending request of every unfinished walk (a phase of its step: the potential here, the
    grid, refinement, segment checks of its caps, the look-ahead) together: the point
    requests with one ``scene.distance`` call over all their points and one potential
    evaluation, the ``'search'`` requests as one :func:`search_caps_steps` over all their
    caps (:meth:`_search_together`) and the ``'ahead'`` ones as one :func:`ahead_steps`
    (:meth:`_ahead_together`).
    ``cancel`` is called once before the first round and once per round; every walk
    checks the last answer at the start of each of its steps, as a walk run alone does.
    """

    def __init__(self, problem: PlanningProblem, specs: Sequence[Tuple[str, float]],
                 cancel: Optional[CancelCallback], bound=None) -> None:
        self.problem, self.cfg, self.scene, self.cancel = problem, problem.config, \
            problem.scene, cancel
        self._cancelled = False
        walk_cancel = None if cancel is None else (lambda: self._cancelled)
        self.walks, self.forward, self._setups = [], [], []
        for variant, n in specs:
            origin, target, first_axis, exact, cos_junction, forward = walk_setup(
                problem, variant, n)
            walk = VariableStepWalk(problem, origin, target, walk_cancel, n, cos_junction)
            walk.speculate = len(specs) == 1
            walk.bound = bound
            self.walks.append(walk)
            self.forward.append(forward)
            self._setups.append((first_axis, exact))

    def run(self, on_end=None) -> None:
        """
        Run every walk to its end (class docstring).

        ``on_end(walks)``, when given, is called after every round with the walks
        (indices) that ended in it, before the next round.
        """
        if self.cancel is not None:
            self._cancelled = bool(self.cancel())
        pending = []                # (index, walk, generator, request)
        ended = []
        for k, (walk, (first_axis, exact)) in enumerate(zip(self.walks, self._setups)):
            steps = walk.walk_steps(first_axis, exact)
            request = advance(steps, None)
            if request is not None:
                pending.append((k, walk, steps, request))
            else:
                ended.append(k)
        if ended and on_end is not None:
            on_end(np.array(ended))
        while pending:
            replies = self._answer([item[3] for item in pending],
                                   [item[1].target for item in pending])
            for kind, together in (('search', self._search_together),
                                   ('ahead', self._ahead_together)):
                mine = [k for k, item in enumerate(pending) if item[3][0] == kind]
                if mine:
                    values = together([pending[k][1] for k in mine],
                                      [pending[k][3][1] for k in mine])
                    for k, value in zip(mine, values):
                        replies[k] = value
            if self.cancel is not None:
                self._cancelled = bool(self.cancel())
            still, ended = [], []
            for (number, walk, steps, _), reply in zip(pending, replies):
                request = advance(steps, reply)
                if request is not None:
                    still.append((number, walk, steps, request))
                else:
                    ended.append(number)
            pending = still
            if self.walks and self.walks[0].bound is not None:
                self.raise_psi_low([item[0] for item in pending])
            if ended and on_end is not None:
                on_end(np.array(ended))

    def raise_psi_low(self, numbers) -> None:
        """
        Raise ``psi_low`` of the walks ``numbers`` by the vertex event their step fixed.

        As :meth:`EqualStepBatch.raise_psi_low`, for the walks that chose a point since
        the last round, all in one :func:`fixed_vertex_events` call; the walk's bound test
        uses it from its next step on.
        """
        rows = []
        for number in numbers:
            walk = self.walks[number]
            if len(walk.points) != walk.events_seen:
                walk.events_seen = len(walk.points)
                rows.append((walk, self.forward[number]))
        if not rows:
            return
        counts = np.array([len(walk.points) for walk, _ in rows])
        polylines = np.zeros((len(rows), int(counts.max()), 3))
        for k, (walk, _) in enumerate(rows):
            polylines[k, :counts[k]] = walk.points
        psi = fixed_vertex_events(polylines, counts, np.array([f for _, f in rows]),
                                  np.array([walk.next_event for walk, _ in rows]),
                                  self.cfg.robot.link_length)
        for (walk, forward), value in zip(rows, psi.tolist()):
            if value == value:                  # not nan: a pair was fixed
                walk.psi_low = max(walk.psi_low, value)
                walk.next_event += forward

    def _answer(self, requests, targets) -> list:
        """
        Answer the 'eval' and 'dist' requests of a round with one distance call.

        ``targets`` holds the attraction point of each request's walk. Returns one reply
        per request (None for the 'search' and 'ahead' ones).
        """
        cfg = self.cfg
        plain = [k for k, request in enumerate(requests) if request[0] in ('eval', 'dist')]
        replies = [None] * len(requests)
        if not plain:
            return replies
        sizes = [requests[k][1].size // 3 for k in plain]
        flat = np.concatenate([requests[k][1].reshape(-1, 3) for k in plain])
        d_all = self.scene.distance(flat)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        for j, k in enumerate(plain):
            replies[k] = d_all[offsets[j]:offsets[j + 1]].reshape(requests[k][1].shape[:-1])
        evals = [j for j, k in enumerate(plain) if requests[k][0] == 'eval']
        if evals:
            index = np.concatenate([np.arange(offsets[j], offsets[j + 1]) for j in evals])
            repeated = np.repeat(np.array([targets[plain[j]] for j in evals]),
                                 [sizes[j] for j in evals], axis=0)
            energy, _ = energy_of(flat[index], d_all[index], repeated, cfg.readings.aim_distance,
                                  cfg.readings.potential_join)
            start = 0
            for j in evals:
                k = plain[j]
                replies[k] = (energy[start:start + sizes[j]].reshape(replies[k].shape),
                              replies[k])
                start += sizes[j]
        return replies

    def _row_evaluator(self, targets: np.ndarray):
        """Return ``evaluate(points (R, M, 3), rows (R,))`` with the target ``targets[row]``."""
        readings = self.cfg.readings
        return lambda points, rows: energy_rows(self.scene, points, targets[rows],
                                                readings.aim_distance, readings.potential_join)

    def _search_together(self, walks, searches) -> list:
        """
        Run the :func:`.search.search_caps_steps` of several walks as one search.

        ``searches`` holds each walk's arguments. The search is row by row (every cap's or
        group's choice depends on its own rows only), so each walk gets the value of its
        own search: its rows of the joint one. (A walk's union searches run inline, as
        point requests: :meth:`.walk.VariableStepWalk._search`.)
        """
        counts = [len(args[1]) for args in searches]
        offsets = np.concatenate([[0], np.cumsum(counts)])
        joined = [np.concatenate([args[i] for args in searches]) for i in range(1, 7)]
        targets = np.repeat(np.array([walk.target for walk in walks]), counts, axis=0)
        own = [(j, args[7]) for j, args in enumerate(searches) if args[7] is not None]
        prefer = None
        if own:
            def mask(rows, candidates):
                out = np.zeros(candidates.shape[:2], bool)
                for j, (_, walk_mask) in own:
                    mine = (rows >= offsets[j]) & (rows < offsets[j + 1])
                    if mine.any():
                        out[mine] = walk_mask(rows[mine] - offsets[j], candidates[mine])
                return out
            prefer = (np.concatenate([offsets[j] + p[0] for j, p in own]), mask)
        evaluate = self._row_evaluator(targets)
        found = serve(search_caps_steps(searches[0][0], *joined, prefer, searches[0][8]),
                      evaluate, self.scene.distance)
        return [tuple(value[offsets[j]:offsets[j + 1]] for value in found[:5]) +
                (found[5][offsets[j]:offsets[j + 1]] - offsets[j],)
                for j in range(len(searches))]

    def _ahead_together(self, walks, aheads) -> list:
        """Run the :func:`ahead_steps` of several walks as one (each group is its own)."""
        counts = [len(args[0]) for args in aheads]
        firsts = np.concatenate([[0], np.cumsum([args[5] for args in aheads])])
        joined = [np.concatenate([args[i] for args in aheads]) for i in range(4)]
        groups = np.concatenate([firsts[j] + args[4] for j, args in enumerate(aheads)])
        targets = np.repeat(np.array([walk.target for walk in walks]), counts, axis=0)

        evaluate = self._row_evaluator(targets)
        found = serve(ahead_steps(*joined, groups, int(firsts[-1]), aheads[0][6]),
                      evaluate, self.scene.distance)
        return [found[firsts[j]:firsts[j + 1]] for j in range(len(aheads))]
