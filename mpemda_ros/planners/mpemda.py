"""MPE-MDA: the minimum-potential point inside the deflection-limited selection range.

The six variants of Section III:

=======  ==========  =============================  ============================
variant  step        direction                      first discrete point
=======  ==========  =============================  ============================
ES1      equal l_n   forward: knee -> goal          cap of 2 psi_max/(n+1) about +X
ES2      equal l_n   backward: goal -> knee         fixed direction (0, 0, 1)
ES3      equal l_n   backward: goal -> knee         free (whole sphere)
VS1-3    variable    as ES1-3                       as ES1-3
=======  ==========  =============================  ============================

Each step takes, from the current point P_w with incoming direction u_w, the point of
minimum potential E (Eq. 7) on the selection surface {P_w + l_n v : angle(v, u_w) <=
gamma_n} (ES, Eq. 10-14) or in the union of such surfaces over the allowed n_{w+1}
(VS, Eq. 15-17). The minimum is searched over a dense, evenly spread candidate set (one
array evaluation), then refined twice on finer patches around the best candidate, so that
results do not hinge on the grid. The search ends when the target is within one step
(Section III), and the remaining gap is closed by a straight segment.

Beyond the paper (paper_notes.md, point 5), each step:

* never picks a candidate inside the clearance, or whose segment from P_w comes closer
  than the clearance, while a free one exists; an unavoidable step into an obstacle stops
  the plan with COLLISION;
* detects circling the goal (ORBITING: no progress for one full turn of the smallest
  turning radius l_n / (2 sin(gamma_n / 2)) near the target) and stalling far from it
  (LOCAL_MINIMUM); a step cap bounds everything, and ``cancel`` is checked at every step.

The junction of a backward path with the straight feed (and the last connection of any
path) is not angle limited in the paper; the result's ``info`` says whether it lies
inside the selection range (``junction_ok``, ``final_ok``), and the honest evaluation of
the whole follow-the-leader motion decides feasibility.

VS selection rule (paper_notes.md, point 6): the greedy minimum over the union of caps picks
n = 1 at every step, so VS would collapse to ES with n = 1 (``vs_rule='greedy'`` keeps that
literal rule, for comparison). The default ``'lookahead'`` looks one step ahead: for each
admissible n_{w+1} it takes that cap's minimum-potential point, then the lowest potential
reachable from there in one more (admissible, Eq. 17) step, and chooses the n_{w+1} with
the largest potential decrease per unit path length over the two steps. Short steps win
where the field bends (near obstacles), long steps in open space. Within
``LOOKAHEAD_HORIZON`` longest steps of the target it steps greedily: the two-step rate
favours short steps there, which leave a sharp, unlimited closing segment (measured: with
the look-ahead to the end, no VS1 path of the n_1 sweep met the deflection limit).
VS's ``n`` is n_1, the first step's small-link count, from which Eq. 17 recurs.

Batching: the ES walks run in lockstep, vectorized over walks (:class:`_EqualStepBatch`,
:func:`plan_mpemda_batch`; a single plan is a batch of one): each lockstep step evaluates
the candidates of every active walk in one ``scene.distance`` call, then the refinement
patches in one and the segment checks in one, with the same tests and results as a walk
run alone. A VS step searches all its caps at once the same way (:func:`_search_caps`),
then all their look-ahead steps in one evaluation; the VS walks of a batch run in
lockstep too (:class:`_VariableStepBatch`): each walk runs its own code as a search
generator (:func:`_serve`), and every round answers the pending requests of all walks
together: their point requests with one ``scene.distance`` call, their cap searches as one
:func:`_search_caps_steps` and their look-aheads as one :func:`_ahead_steps` (both row by
row, so every walk gets the value of its own search).

AUTO's early stop: given a bound (:class:`mpemda_ros.evaluation.CompletionBound`), both
batches end a walk before its next step once no completion of it can score a J above the
best J found so far; the candidates are judged as their walks end (``on_end``).
"""

import functools
import math
import time
from typing import List, Optional, Sequence, Tuple

import numpy as np

from mpemda_ros import selection, sweep
from mpemda_ros.problem import (
    assemble_path, CancelCallback, PlanningProblem, PlanResult, PlanStatus)
from mpemda_ros.potential import aim_distance, distance_potential

#: Distances above this count as this far in the potential (an empty scene gives inf).
D_OBS_CAP = 1e3
#: Candidates per refinement patch and number of refinement rounds.
REFINE_CANDIDATES = 24
REFINE_ROUNDS = 2
#: Candidates per cap in the VS look-ahead step.
LOOKAHEAD_CANDIDATES = 60
#: Within this many longest steps of the target the look-ahead rule steps greedily: the
#: look-ahead's two-step rate favours short steps, which end in a sharp closing segment.
LOOKAHEAD_HORIZON = 3.0
#: Best candidates whose segment from the current point is checked at once.
SEGMENT_CHECKS = 8
SEGMENT_SAMPLES = 8
#: Up to this many patch points in one search, the segment checks ride along with the
#: patch evaluation (one distance call fewer per step; :func:`_search_caps_steps`).
SPECULATE_PATCHES = 160
#: The vertex-event deflection a walk has fixed, minus this, bounds its max psi from below
#: (degrees; covers the rounding between it and the evaluation's sweep).
PSI_LOW_MARGIN_DEG = 1e-6


def _length_budget(problem: PlanningProblem, offset: np.ndarray) -> float:
    """Return the longest planned part worth searching: twice the feasible P_long.

    ``offset`` is the walk's target minus its origin.
    """
    low, high = problem.length_bounds
    return 2.0 * max(high - problem.straight_length, 1e-9) + float(np.linalg.norm(offset))


class PotentialField:
    """E = f(d_aim) - f(d_obs) of Eq. 7 for a scene and an attraction point."""

    def __init__(self, scene, target: np.ndarray, aim_form: str = 'squared',
                 join: str = 'paper') -> None:
        self.scene = scene
        self.target = np.asarray(target, dtype=float)
        self.aim_form = aim_form
        self.join = join

    def evaluate(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return (E (M,), d_obs (M,)) for points of shape (M, 3)."""
        return _energy(self.scene, points, self.target, self.aim_form, self.join)


def _energy(scene, points: np.ndarray, targets: np.ndarray, aim_form: str,
            join: str) -> Tuple[np.ndarray, np.ndarray]:
    """Return (E (M,), d_obs (M,)) of points (M, 3), one target (3,) or one per point."""
    return _energy_of(points, scene.distance(points), targets, aim_form, join)


def _energy_rows(scene, points: np.ndarray, row_targets: np.ndarray, aim_form: str,
                 join: str) -> Tuple[np.ndarray, np.ndarray]:
    """Return (E, d_obs), shape (R, M), of points (R, M, 3) with one target (R, 3) per row."""
    count = points.shape[1]
    # One row: its target broadcasts (the same values as repeating it per point).
    targets = row_targets[0] if len(row_targets) == 1 else \
        np.repeat(row_targets, count, axis=0)
    energy, d_obs = _energy(scene, points.reshape(-1, 3), targets, aim_form, join)
    return energy.reshape(-1, count), d_obs.reshape(-1, count)


def _energy_of(points: np.ndarray, d_obs: np.ndarray, targets: np.ndarray, aim_form: str,
               join: str) -> Tuple[np.ndarray, np.ndarray]:
    """Return :func:`_energy` of points (M, 3) whose distances d_obs (M,) are known."""
    d_aim = aim_distance(points, targets, aim_form)
    # A scene without obstacles or walls gives d_obs = inf: cap it so that E stays finite
    # (f(d) = d there, so the cap only shifts E by a constant).
    energy = distance_potential(d_aim, join) - \
        distance_potential(np.minimum(d_obs, D_OBS_CAP), join)
    return energy, d_obs


class _Cap:
    """One selection surface: points origin + length * v, angle(v, axis) <= half_angle."""

    __slots__ = ('axis', 'half_angle', 'length', 'n', 'gamma')

    def __init__(self, axis: np.ndarray, half_angle: float, length: float, n: float,
                 gamma: float) -> None:
        self.axis = axis
        self.half_angle = half_angle
        self.length = length
        self.n = n
        self.gamma = gamma


class _Choice:
    __slots__ = ('point', 'direction', 'energy', 'd_obs', 'cap', 'free')

    def __init__(self, point, direction, energy, d_obs, cap, free):
        self.point = point
        self.direction = direction
        self.energy = energy
        self.d_obs = d_obs
        self.cap = cap
        self.free = free


def _serve(steps, evaluate, distance):
    """Run a search generator, answering its requests directly; return its value.

    A search generator (``*_steps``) yields requests ``(kind, points (..., 3), rows)`` and
    is sent the answer: for ``'eval'`` ``evaluate(points, rows)``, (E, d_obs) of shape
    ``points.shape[:-1]``; for ``'dist'`` the ``distance`` of the points, of that shape;
    for ``'search'`` and ``'ahead'`` (``points`` then holds the arguments of
    :func:`_search_caps_steps` or :func:`_ahead_steps`) the value of that search. Batches
    answer the requests of many searches with one ``scene.distance`` call, and run the
    ``'search'`` and ``'ahead'`` requests of many walks as one search each
    (:class:`_VariableStepBatch`).
    """
    reply = None
    while True:
        try:
            kind, points, rows = steps.send(reply)
        except StopIteration as stop:
            return stop.value
        if kind == 'eval':
            reply = evaluate(points, rows)
        elif kind == 'search':
            reply = _serve(_search_caps_steps(*points), evaluate, distance)
        elif kind == 'ahead':
            reply = _serve(_ahead_steps(*points), evaluate, distance)
        else:
            reply = distance(points.reshape(-1, 3)).reshape(points.shape[:-1])


def _segment_clear_steps(origin: np.ndarray, ends: np.ndarray, clearance: float):
    """Return a mask (S,) of segments origin->ends[s] whose samples all keep the clearance.

    A search generator (:func:`_serve`).
    """
    t = (np.arange(1, SEGMENT_SAMPLES + 1) / SEGMENT_SAMPLES)[None, :, None]
    samples = origin + t * (ends[:, None, :] - origin)
    d = yield 'dist', samples, None
    return (d > clearance).all(axis=1)


def best_on_caps(field: PotentialField, origin: np.ndarray, caps: Sequence[_Cap],
                 clearance: float, count: int = 240,
                 refine: bool = True, check_segments: bool = True,
                 prefer=None) -> Optional[_Choice]:
    """Return the minimum-potential admissible point over the union of selection surfaces.

    Parameters
    ----------
    field : PotentialField
        E and d_obs.
    origin : ndarray, shape (3,)
        The current discrete point P_w.
    caps : sequence of _Cap
        The selection surfaces (one for ES, one per admissible n_{w+1} for VS).
    clearance : float
        Candidates with d_obs <= clearance (or whose segment comes closer) are only taken
        when no other candidate exists.
    count : int
        Candidates per cap.
    refine, check_segments : bool
        Refine around the best candidate; check the segment from ``origin``.
    prefer : callable, optional
        ``prefer(points (M, 3), owner (M,)) -> (M,) bool``: when some free candidate is
        preferred, only preferred ones are taken (the end game, see ``_Walk``).

    Returns
    -------
    _Choice or None
        None when ``caps`` is empty.
    """
    return _serve(_best_on_caps_steps(origin, caps, clearance, count, refine, check_segments,
                                      prefer),
                  lambda points, rows: field.evaluate(points), field.scene.distance)


def _best_on_caps_steps(origin: np.ndarray, caps: Sequence[_Cap], clearance: float,
                        count: int = 240, refine: bool = True, check_segments: bool = True,
                        prefer=None):
    """Return :func:`best_on_caps`; a search generator (:func:`_serve`)."""
    if not caps:
        return None
    directions, lengths, owner = [], [], []
    for index, cap in enumerate(caps):
        dirs = selection.cap_directions(cap.axis, cap.half_angle, count)
        directions.append(dirs)
        lengths.append(np.full(len(dirs), cap.length))
        owner.append(np.full(len(dirs), index))
    directions = np.vstack(directions)
    lengths = np.concatenate(lengths)
    owner = np.concatenate(owner)
    points = origin + directions * lengths[:, None]
    energy, d_obs = yield 'eval', points, None
    free = d_obs > clearance
    if prefer is not None and free.any():
        preferred = free & prefer(points, owner)
        if preferred.any():
            free = preferred
        else:
            prefer = None
    any_free = bool(free.any())
    masked = np.where(free, energy, np.inf) if any_free else energy.copy()
    best = int(np.argmin(masked))
    choice = _Choice(points[best], directions[best], float(energy[best]), float(d_obs[best]),
                     caps[int(owner[best])], bool(free[best]))
    refined = choice
    if refine:
        refined = yield from _refine_steps(origin, choice, clearance, count,
                                           prefer if choice.free else None, int(owner[best]))
    if not (any_free and check_segments):
        return refined
    # The segment from the current point must keep the clearance too: check the refined
    # and the grid choice in one call, then fall back to the next best grid candidates.
    ends = np.vstack([refined.point, choice.point])
    ok = yield from _segment_clear_steps(origin, ends, clearance)
    if ok[0]:
        return refined
    if ok[1]:
        return choice
    masked[best] = np.inf
    while True:
        order = np.argsort(masked)[:SEGMENT_CHECKS]
        order = order[np.isfinite(masked[order])]
        if len(order) == 0:
            # Every free end point has a blocked segment: keep the best end point.
            return refined
        ok = yield from _segment_clear_steps(origin, points[order], clearance)
        if ok.any():
            pick = int(order[int(np.argmax(ok))])
            return _Choice(points[pick], directions[pick], float(energy[pick]),
                           float(d_obs[pick]), caps[int(owner[pick])], True)
        masked[order] = np.inf


def _refine_steps(origin: np.ndarray, choice: _Choice, clearance: float, count: int,
                  prefer=None, owner: int = 0):
    """Search finer patches around the best direction, inside its cap, in one evaluation.

    The patches have the grid's covering radius and a third of it (REFINE_ROUNDS scales).
    A search generator (:func:`_serve`) returning the refined :class:`_Choice`.
    """
    cap = choice.cap
    cap_area = 2.0 * math.pi * (1.0 - math.cos(min(cap.half_angle, math.pi)))
    radius = 1.5 * math.sqrt(cap_area / max(count, 1))
    axis = cap.axis / np.linalg.norm(cap.axis)
    cos_limit = math.cos(min(cap.half_angle, math.pi))
    patches = [selection.cap_directions(choice.direction, radius / 3.0 ** k,
                                        REFINE_CANDIDATES)[1:] for k in range(REFINE_ROUNDS)]
    dirs = np.vstack(patches)
    dirs = dirs[dirs @ axis >= cos_limit - 1e-12]
    if len(dirs) == 0:
        return choice
    points = origin + cap.length * dirs
    energy, d_obs = yield 'eval', points, None
    ok = d_obs > clearance if choice.free else np.ones(len(dirs), bool)
    ok &= energy < choice.energy
    if prefer is not None:
        ok &= prefer(points, np.full(len(points), owner))
    if not ok.any():
        return choice
    best = int(np.argmin(np.where(ok, energy, np.inf)))
    return _Choice(points[best], dirs[best], float(energy[best]), float(d_obs[best]), cap,
                   choice.free)


#: Reasons of a walk's end (the walks alone and the ES batch word them alike).
_STEP_CAP = 'step cap of %d reached %.2f from the target'
_OVER_BUDGET = 'path longer than %.1f (%.2f planned, %.2f still to go): no admissible path ' \
    'within the length budget'
_COLLIDING = 'step %d enters an obstacle: every candidate of the selection range is inside one'
_CIRCLED = 'circling the target: turned a full circle within %.2f of it without coming ' \
    'within one step (%.2f away)'
_STALLED = {PlanStatus.ORBITING: 'circling the target: no progress for %d steps at %.2f from it',
            PlanStatus.LOCAL_MINIMUM: 'no progress toward the target for %d steps at %.2f '
            'from it'}


class _Walk:
    """Point-by-point greedy search from an origin toward an attraction point."""

    def __init__(self, problem: PlanningProblem, origin: np.ndarray, target: np.ndarray,
                 cancel: Optional[CancelCallback]) -> None:
        cfg = problem.config
        self.problem = problem
        self.cfg = cfg
        self.scene = problem.scene
        self.origin = np.asarray(origin, float)
        self.target = np.asarray(target, float)
        self.cancel = cancel
        self.psi_max = math.radians(cfg.psi_max_deg)
        self.field = PotentialField(problem.scene, self.target, cfg.aim_distance,
                                    cfg.potential_join)
        self.points: List[np.ndarray] = [self.origin.copy()]
        self.status = PlanStatus.SUCCEEDED
        self.reason = ''
        self.steps = 0
        self.final_ok = True
        # Set for backward walks that end on the knee: the first-point angle there.
        self.junction_angle: Optional[float] = None
        self.chosen_n: List[float] = []
        # AUTO's early stop (mpemda_ros.evaluation.CompletionBound): set by a batch.
        self.bound = None
        self.pruned = False
        self.min_d_obs = math.inf        # smallest d_obs at the chosen points
        # A lower bound of max psi (deg) from the vertex events fixed so far (set by a
        # batch, see _VariableStepBatch._raise_psi_low), the points it has looked at and,
        # for forward walks, the next vertex to try.
        self.psi_low = 0.0
        self.events_seen = 0
        self.next_event = 0

    def run(self, first_axis: Optional[np.ndarray], exact_first: bool = False) -> None:
        """Walk until the target is within one step, or fail with a status."""
        _serve(self.walk_steps(first_axis, exact_first), self._evaluate_sets, self.scene.distance)

    def _evaluate_sets(self, points: np.ndarray, rows=None):
        """Return (E, d_obs), shape points.shape[:-1], of points (..., 3) in one evaluation."""
        energy, d_obs = self.field.evaluate(points.reshape(-1, 3))
        return energy.reshape(points.shape[:-1]), d_obs.reshape(points.shape[:-1])

    # The step rule: VS overrides step and the state methods.
    def walk_steps(self, first_axis: Optional[np.ndarray], exact_first: bool = False):
        """Run the walk as a search generator (:func:`_serve`; :meth:`run`)."""
        cfg = self.cfg
        point = self.origin
        state = self.initial_state(first_axis)
        best_distance = _norm(self.target - point)
        since_progress = 0
        patience = self.patience()
        # Heading change accumulated while near the target: a full turn there is an orbit.
        near_radius = 3.0 * self.turning_radius()
        turned_near = 0.0
        heading = None
        travelled = 0.0
        budget = self.length_budget()
        if exact_first and first_axis is not None:
            axis = np.asarray(first_axis, float)
            axis = axis / np.linalg.norm(axis)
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
                self.status, self.reason = PlanStatus.CANCELLED, 'cancelled by the caller'
                return
            remaining = _norm(self.target - point)
            in_reach = remaining <= self.reach(state) + 1e-12
            if in_reach or (cfg.final_connection == 'endgame' and
                            remaining <= self.closing_reach(state) + 1e-12):
                closing_ok = self.final_in_range(point, state) and self.junction_in_range(point)
                if (cfg.final_connection == 'paper' and in_reach) or closing_ok:
                    self.final_ok = closing_ok
                    self.points.append(self.target.copy())
                    return
            if self.steps >= cfg.max_steps:
                self.status = PlanStatus.NO_PATH
                self.reason = _STEP_CAP % (cfg.max_steps, remaining)
                return
            if travelled + remaining > budget:
                self.status = PlanStatus.NO_PATH
                self.reason = _OVER_BUDGET % (budget, travelled, remaining)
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
                self.reason = 'no admissible selection range at step %d' % (self.steps + 1)
                return
            self.steps += 1
            self.min_d_obs = min(self.min_d_obs, float(choice.d_obs))
            if choice.d_obs <= 0.0:
                self.points.append(choice.point)
                self.status = PlanStatus.COLLISION
                self.reason = _COLLIDING % self.steps
                return
            step_vector = choice.point - point
            step_length = _norm(step_vector)
            travelled += step_length
            new_heading = step_vector / max(step_length, 1e-12)
            distance = _norm(self.target - choice.point)
            if heading is not None and distance < near_radius:
                turned_near += math.acos(min(max(float(new_heading @ heading), -1.0), 1.0))
            heading = new_heading
            point = choice.point
            self.points.append(point)
            if turned_near > 2.0 * math.pi:
                self.status = PlanStatus.ORBITING
                self.reason = _CIRCLED % (near_radius, distance)
                return
            if distance < best_distance - 1e-9:
                best_distance = distance
                since_progress = 0
            else:
                since_progress += 1
            if since_progress > patience:
                self.status = PlanStatus.ORBITING if best_distance < near_radius else \
                    PlanStatus.LOCAL_MINIMUM
                self.reason = _STALLED[self.status] % (since_progress, distance)
                return

    def length_budget(self) -> float:
        """Return the longest planned part worth searching: twice the feasible P_long."""
        return _length_budget(self.problem, self.target - self.origin)

    def turning_radius(self) -> float:
        """Return the smallest turning radius of the walk, L / (2 sin(psi_max / 2))."""
        return self.cfg.link_length / (2.0 * math.sin(self.psi_max / 2.0))

    def patience(self) -> int:
        """Return the steps without progress allowed: one full turn at the smallest radius."""
        step = self.min_length()
        return int(math.ceil(2.0 * math.pi * self.turning_radius() / step)) + 2

    def closing_mask(self, point: np.ndarray, candidates: np.ndarray, reach: float,
                     half_angle: float) -> np.ndarray:
        """Return which candidates would let the next step close on the target in range.

        For the end game: from candidate q (reached from ``point``), the target must be within
        ``reach``, the closing segment within ``half_angle`` of the step point -> q, and for
        backward plans the junction with the straight feed within the first point's range.

        Parameters
        ----------
        point : ndarray, shape (3,)
            The current discrete point.
        candidates : ndarray, shape (M, 3)
            Candidate next points.
        reach, half_angle : float
            Termination distance and closing cap half-angle after the step.

        Returns
        -------
        ndarray of bool, shape (M,)
        """
        heading = candidates - point
        heading /= np.linalg.norm(heading, axis=1)[:, None]
        delta = self.target - candidates
        dist = np.linalg.norm(delta, axis=1)
        safe = np.maximum(dist, 1e-12)
        ok = dist <= reach
        ok &= (np.einsum('ij,ij->i', delta, heading) / safe >= math.cos(half_angle) - 1e-9) | \
            (dist < 1e-9)
        if self.junction_angle is not None:
            ok &= (-delta[:, 0] / safe >= math.cos(self.junction_angle) - 1e-9) | (dist < 1e-9)
        return ok

    def closing_reach(self, state) -> float:
        """Return the longest closing segment the end game accepts (one step)."""
        return self.reach(state)

    def endgame(self, point: np.ndarray, horizon: float) -> bool:
        """Return whether the end game applies: the target within ``horizon`` of ``point``."""
        return self.cfg.final_connection == 'endgame' and \
            float(np.linalg.norm(self.target - point)) <= horizon

    def junction_in_range(self, point: np.ndarray) -> bool:
        """Return whether a backward path's closing segment meets the straight feed in range.

        Seen forward, the segment from the knee to ``point`` is the first planned step, so
        it must lie within the first point's range 2 psi_max / (n + 1) about +X.
        """
        if self.junction_angle is None:
            return True
        delta = point - self.target
        norm = np.linalg.norm(delta)
        if norm < 1e-12:
            return True
        return float(delta[0] / norm) >= math.cos(self.junction_angle) - 1e-9

    def final_in_range(self, point: np.ndarray, state) -> bool:
        """Return whether the closing segment to the target lies inside the selection cap."""
        axis, half_angle = self.final_cap(state)
        if axis is None:
            return True
        delta = self.target - point
        norm = np.linalg.norm(delta)
        if norm < 1e-12:
            return True
        return float(np.dot(delta / norm, axis)) >= math.cos(half_angle) - 1e-9


class _EqualStepWalk(_Walk):
    """MPE-MDA-ES (Eq. 10-14) walked alone: :meth:`_Walk.walk_steps` with the ES step.

    Constant step l_n and turn gamma_n = psi_max / n; the first selection surface is the
    cap of 2 psi_max / (n + 1) about the first axis (ES1, ES2), the whole sphere (ES3), or
    ES2's exact first step. A step is one row of :class:`_EqualStepBatch`'s search
    (:func:`_search_caps_steps` on the walk's cap, refined, segments checked), so a walk
    alone chooses the points a batch does; its end tests run on plain numbers, where the
    batch spends a numpy call per test on one-element arrays. The batch tests check the
    two against each other.
    """

    def __init__(self, problem, origin, target, cancel, n: float,
                 first_axis: Optional[np.ndarray]) -> None:
        super().__init__(problem, origin, target, cancel)
        cfg = self.cfg
        count = int(cfg.candidates)
        self.n = float(n)
        self.length = float(selection.small_link_length(n, self.psi_max, cfg.link_length))
        self.gamma = float(selection.small_link_angle(n, self.psi_max))
        if first_axis is None:
            self.first_axis, self.first_half = np.array([0.0, 0.0, 1.0]), math.pi
        else:
            self.first_axis = np.asarray(first_axis, float)
            self.first_half = float(selection.first_point_angle(n, self.psi_max))
        # The first surface's and the later surfaces' (candidates, patches, cos limit), as
        # the batch's rows of shape (1, ...).
        self._surfaces = [(selection.cap_local(half, count)[None],
                           _patch_local(half, count)[None],
                           np.array([math.cos(min(half, math.pi))]))
                          for half in (self.first_half, self.gamma)]
        self._length = np.array([self.length])
        self.speculate = self._surfaces[0][1].shape[1] <= SPECULATE_PATCHES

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
        """Take one ES step; a search generator (:func:`_serve`) returning (choice, state)."""
        axis, started = state
        local, patch, cos_limit = self._surfaces[started]
        prefer = None
        if self.cfg.final_connection == 'endgame' and \
                _norm(self.target - point) <= 2.0 * self.length:
            cos_junction = 1.0 if self.junction_angle is None else \
                math.cos(self.junction_angle)
            prefer = (np.zeros(1, int), lambda rows, candidates: _closing_masks(
                point[None], candidates, self.target[None], self._length,
                np.array([math.cos(self.gamma)]), np.array([self.junction_angle is not None]),
                np.array([cos_junction])))
        found = yield from _search_caps_steps(self.cfg.clearance, point[None], axis[None],
                                              self._length, local, patch, cos_limit, prefer,
                                              self.speculate)
        self.chosen_n.append(self.n)
        choice = _Choice(found[0][0], found[1][0], float(found[2][0]), float(found[3][0]),
                         None, bool(found[4][0]))
        return choice, (choice.direction, True)


class _VariableStepWalk(_Walk):
    """MPE-MDA-VS: n_{w+1} chosen per step from ``vs_n_set`` with Eq. 15-17 (look-ahead).

    ``first_n`` (the planner's ``n``) is n_1, the small-link count of the first step, from
    which the recursion of Eq. 17 starts; None lets the first step choose from the set too.
    The state is (axis, n_w, gamma_{n_w}, first).
    """

    def __init__(self, problem, origin, target, cancel, first_n: Optional[float] = None) -> None:
        super().__init__(problem, origin, target, cancel)
        self.n_set = np.array(sorted(set(float(v) for v in self.cfg.vs_n_set)))
        self.first_n = first_n
        self.n = first_n
        self._lengths = {}
        self._min_length = None
        self._admissible = {}
        self._stacks = {}
        # (point, E there) of the last choice: the next step starts from it and need not
        # evaluate E again (one distance round fewer per step).
        self._known_energy = None
        # Segment checks with the patches (_search_caps_steps): for a walk run alone; a
        # batch of walks shares its distance calls anyway (_VariableStepBatch).
        self.speculate = True

    def length_of(self, n: float) -> float:
        """Return l_n (Eq. 14), cached."""
        if n not in self._lengths:
            self._lengths[n] = float(selection.small_link_length(n, self.psi_max,
                                                                 self.cfg.link_length))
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

    def caps(self, state) -> List[_Cap]:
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
            return [_Cap(np.array([0.0, 0.0, 1.0]), math.pi, length, n, gamma)
                    for n, gamma, length in admissible]
        return [_Cap(axis, gamma, length, n, gamma) for n, gamma, length in admissible]

    def reach(self, state) -> float:
        """Return the termination distance: the longest admissible step (Section III).

        (The shortest one would make the walk overshoot a target that lies between the two.)
        """
        caps = self.caps(state)
        return max(c.length for c in caps) if caps else self.min_length()

    def final_cap(self, state):
        """Return the widest admissible cap for the closing segment."""
        caps = self.caps(state)
        if not caps or state[0] is None:
            return (None, math.pi)
        return (state[0], max(c.half_angle for c in caps))

    def next_state(self, choice: '_Choice', cap: _Cap):
        """Return the state after stepping on ``cap`` to ``choice``."""
        return (choice.direction, float(cap.n), float(cap.gamma), False)

    def step(self, point, state):
        """Choose n_{w+1} by ``config.vs_rule`` (module docstring), then step.

        A search generator (:func:`_serve`) returning (choice or None, next state).
        """
        caps = self.caps(state)
        if not caps:
            return None, state
        rule = self.cfg.vs_rule
        longest = max(c.length for c in caps)
        closing = self.endgame(point, 2.0 * longest)
        near = float(np.linalg.norm(self.target - point)) <= LOOKAHEAD_HORIZON * longest
        if (rule == 'greedy' or (rule == 'lookahead' and near)) and not closing:
            # The paper's literal rule: minimum E over the union of the caps.
            choice = yield from _best_on_caps_steps(point, caps, self.cfg.clearance,
                                                    count=self.cfg.candidates)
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
                # This step sets up an in-range closing: the first (longest n... set order)
                # such cap wins over any score.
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

    def _search_each(self, point: np.ndarray, caps: List[_Cap], closing: bool):
        """Return each cap's ``best_on_caps(point, [cap])`` and whether it sets up a closing.

        The closing flag is the end game's in-range test of the choice; all caps are
        searched in one evaluation per phase (:func:`_search_caps`). A search generator
        (:func:`_serve`).
        """
        count = self.cfg.candidates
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
        halves = tuple(cap.half_angle for cap in caps)
        stacks = self._stacks.get(halves)
        if stacks is None:
            # The candidate and patch directions of these caps about +Z (read-only, reused
            # by every step with the same half-angles).
            stacks = (np.array([selection.cap_local(half, count) for half in halves]),
                      np.array([_patch_local(half, count) for half in halves]),
                      np.array([math.cos(min(half, math.pi)) for half in halves]))
            self._stacks[halves] = stacks
        # One request for the whole search: a batch runs those of all its walks as one.
        found = yield 'search', (
            self.cfg.clearance, np.tile(point, (size, 1)),
            np.array([cap.axis for cap in caps], float), np.array([cap.length for cap in caps]),
            stacks[0], stacks[1], stacks[2], prefer, self.speculate), None
        hits = np.zeros(size, bool)
        if prefer is not None:
            rows = with_pref[found[4][with_pref]]
            if len(rows):
                hits[rows] = prefer[1](rows, found[0][rows][:, None, :])[:, 0]
        choices = [_Choice(found[0][k], found[1][k], float(found[2][k]), float(found[3][k]),
                           cap, bool(found[4][k])) for k, cap in enumerate(caps)]
        return choices, hits.tolist()

    def _closing_masks(self, point, candidates, reach, cos_half):
        """Return :meth:`_Walk.closing_mask` for candidate sets (R, M, 3) from ``point``."""
        size = len(candidates)
        junction = self.junction_angle is not None
        return _closing_masks(
            np.tile(point, (size, 1)), candidates, np.tile(self.target, (size, 1)), reach,
            cos_half, np.full(size, junction),
            np.full(size, math.cos(self.junction_angle) if junction else 1.0))

    def _look_ahead(self, choices: List[Optional[_Choice]]):
        """Return, per choice, (E, step length, free) of the best next step (or None).

        That is ``best_on_caps(choice.point, caps(next state), LOOKAHEAD_CANDIDATES,
        refine=False, check_segments=False)``, all choices in one evaluation. A search
        generator (:func:`_serve`).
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
                                self.cfg.clearance), None)

    def _closing_preference(self, cap: _Cap):
        """Return (reach, half-angle) of the end-game preference for steps on ``cap``.

        None when no cap follows it.
        """
        after = self.caps((cap.axis, float(cap.n), float(cap.gamma), False))
        if not after:
            return None
        return max(c.length for c in after), max(c.half_angle for c in after)


class _WalkOutcome:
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
    """Return the deflection of the chord pair from a vertex of each polyline (degrees).

    The chords are those of the follow-the-leader motion (:mod:`mpemda_ros.sweep`): from
    the vertex p, C1 = [p, n1] with n1 where the polyline, walked in ``direction``, first
    leaves the ball of radius L about p, and C2 = [n1, n2] likewise from n1; the result is
    the angle between them, the deflection of the joint at n1 when a joint is at p. The
    sweep of the evaluation samples it at every vertex of the path (an event), so for a
    walk it is a lower bound of the max psi of every completion once the pair lies within
    the planned part (:class:`mpemda_ros.evaluation.CompletionBound`).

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


def _fixed_vertex_events(polylines: np.ndarray, counts: np.ndarray, forward: np.ndarray,
                         next_event: np.ndarray, link_length: float) -> np.ndarray:
    """Return the vertex event each walk's last step fixed, as a psi lower bound (deg).

    Backward walks: the pair from the point just chosen toward the goal (all of it is
    planned). Forward walks: the pair from the vertex ``next_event``, once it ends before
    the point just chosen (the caller then moves on to the next vertex).

    Parameters
    ----------
    polylines : ndarray, shape (R, K, 3)
        Each walk's points in walk order (``counts`` (R,) of them).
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


def _norm(vector: np.ndarray) -> float:
    """Return |vector| of a (3,) array: ``np.linalg.norm``'s value (sqrt of the dot), sooner."""
    return math.sqrt(vector.dot(vector))


def _norms(vectors: np.ndarray) -> np.ndarray:
    """Return the Euclidean norms of the last axis, shape vectors.shape[:-1]."""
    return np.sqrt(np.add.reduce(vectors * vectors, axis=-1))


class _EqualStepBatch:
    """MPE-MDA-ES walks (Eq. 10-14) run in lockstep, vectorized over the walks.

    Each walk (one (variant, n) of ES1-3) has a constant step l_n and turn gamma_n =
    psi_max / n; its first selection surface is the cap of 2 psi_max / (n + 1) about its
    first axis (ES1, ES2), the whole sphere (ES3), or ES2's exact first step. The state
    is arrays over the W walks; one lockstep step evaluates the candidates of every
    active walk in one ``scene.distance`` call, then the refinement patches in one, then
    the segment checks in one (plus one per fallback round, rare). The tests and their
    order are those of :meth:`_Walk.run` with the ES step of :func:`best_on_caps` and
    :func:`_refine`, per walk: in-reach closing by ``final_connection``, step cap, length
    budget, collision, orbit and stall; ``cancel`` is checked once per lockstep step and
    stops every unfinished walk with CANCELLED. With a ``bound``
    (:class:`mpemda_ros.evaluation.CompletionBound`), walks that cannot beat its ``best_J``
    any more are abandoned (NO_PATH, ``pruned``) before their next step.
    """

    def __init__(self, problem: PlanningProblem, specs: Sequence[Tuple[str, float]],
                 cancel: Optional[CancelCallback], bound=None) -> None:
        cfg = problem.config
        self.problem, self.cfg, self.scene, self.cancel = problem, cfg, problem.scene, cancel
        self.bound = bound
        self.psi_max = psi_max = math.radians(cfg.psi_max_deg)
        count = int(cfg.candidates)
        turning = cfg.link_length / (2.0 * math.sin(psi_max / 2.0))
        self.near_radius = 3.0 * turning
        size = len(specs)
        self.size = size
        origin, target, axis0 = np.zeros((size, 3)), np.zeros((size, 3)), np.zeros((size, 3))
        local, patches = [[], []], [[], []]
        names = ('length', 'budget', 'gamma', 'cos_gamma', 'cos_first', 'cos_limit0', 'cos_limit1',
                 'cos_junction', 'best_distance')
        values = {name: np.zeros(size) for name in names}
        self.has_junction = np.zeros(size, bool)
        self.patience = np.zeros(size, int)
        self.n = np.zeros(size)
        exact_axes = {}
        # Setup: the scalar per-walk constants, computed exactly as the single walk does.
        self.forward = np.zeros(size, bool)
        for w, (variant, n) in enumerate(specs):
            o, t, first_axis, exact, junction, forward = _walk_setup(problem, variant, n)
            origin[w], target[w], self.forward[w] = o, t, forward
            length = float(selection.small_link_length(n, psi_max, cfg.link_length))
            gamma = float(selection.small_link_angle(n, psi_max))
            if first_axis is None:
                axis0[w], half0 = (0.0, 0.0, 1.0), math.pi
            else:
                axis0[w], half0 = first_axis, float(selection.first_point_angle(n, psi_max))
            if exact and first_axis is not None:
                exact_axes[w] = np.asarray(first_axis, float) / np.linalg.norm(first_axis)
            for k, half in enumerate((half0, gamma)):
                local[k].append(selection.cap_local(half, count))
                patches[k].append(_patch_local(half, count))
            self.n[w] = n
            values['length'][w], values['gamma'][w] = length, gamma
            values['cos_gamma'][w] = math.cos(gamma)
            values['cos_first'][w] = math.cos(half0)
            values['cos_limit0'][w] = math.cos(min(half0, math.pi))
            values['cos_limit1'][w] = math.cos(min(gamma, math.pi))
            if junction is not None:
                self.has_junction[w] = True
                values['cos_junction'][w] = math.cos(junction)
            values['best_distance'][w] = np.linalg.norm(t - o)
            values['budget'][w] = _length_budget(problem, t - o)
            self.patience[w] = int(math.ceil(2.0 * math.pi * turning / length)) + 2
        for name in names:
            setattr(self, name, values[name])
        self.origin, self.target = origin, target
        # Row w: walk w's first surface, row size + w: its later ones (gathered per step).
        self.local = np.array(local[0] + local[1])
        self.patches = np.array(patches[0] + patches[1])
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
        # and, for forward walks, the next vertex to try (_fixed_vertex_events).
        self.psi_low = np.zeros(size)
        self.next_event = np.zeros(size, int)
        self.active = np.ones(size, bool)
        self.status = [PlanStatus.SUCCEEDED] * size
        self.reason = [''] * size
        self._buffer = np.zeros((size, min(cfg.max_steps + 3, 64), 3))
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
        return _energy_rows(self.scene, points, self.target[walks], self.cfg.aim_distance,
                            self.cfg.potential_join)

    def _closing_mask(self, walks, point, candidates):
        """Return :meth:`_Walk.closing_mask` for candidates (J, M, 3) after an ES step."""
        return _closing_masks(point, candidates, self.target[walks], self.length[walks],
                              self.cos_gamma[walks], self.has_junction[walks],
                              self.cos_junction[walks])

    def run(self, on_end=None) -> None:
        """Step every walk until it ends (module docstring; :meth:`_Walk.run`).

        ``on_end(walks)``, when given, is called after every lockstep step with the walks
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
            self._stop(walks, PlanStatus.CANCELLED, ['cancelled by the caller'] * len(walks))
            return
        delta = self.target[walks] - self.point[walks]
        remaining = _norms(delta)
        in_reach = remaining <= self.length[walks] + 1e-12
        if np.count_nonzero(in_reach):
            close = remaining < 1e-12
            safe = np.where(close, 1.0, remaining)
            cos_half = np.where(self.started[walks], self.cos_gamma[walks],
                                self.cos_first[walks])
            final_in = close | (np.einsum('jk,jk->j', delta / safe[:, None],
                                          self.axis[walks]) >= cos_half - 1e-9)
            junction_in = close | ~self.has_junction[walks] | \
                (-delta[:, 0] / safe >= self.cos_junction[walks] - 1e-9)
            closing_ok = final_in & junction_in
            done = in_reach & ((cfg.final_connection == 'paper') | closing_ok)
            if np.count_nonzero(done):
                ended = walks[done]
                self.final_ok[ended] = closing_ok[done]
                self._append(ended, self.target[ended])
                self._stop(ended, PlanStatus.SUCCEEDED, [''] * len(ended))
        capped = self.active[walks] & (self.steps[walks] >= cfg.max_steps)
        if np.count_nonzero(capped):
            self._stop(walks[capped], PlanStatus.NO_PATH, [
                _STEP_CAP % (cfg.max_steps, r) for r in remaining[capped]])
        over = self.active[walks] & (self.travelled[walks] + remaining >
                                     self.budget[walks])
        if np.count_nonzero(over):
            self._stop(walks[over], PlanStatus.NO_PATH, [
                _OVER_BUDGET % (b, t, r) for b, t, r in zip(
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
        """Take one ES step for each of ``walks`` (best_on_caps + _refine, vectorized)."""
        point, started = self.point[walks], self.started[walks]
        length = self.length[walks]
        prefer = None
        if self.cfg.final_connection == 'endgame':
            end = np.flatnonzero(remaining <= 2.0 * length)
            if len(end):
                prefer = (end, lambda rows, candidates: self._closing_mask(
                    walks[rows], point[rows], candidates))
        choice = _search_caps(
            lambda points, rows: self._evaluate(points, walks[rows]), self.scene,
            self.cfg.clearance, point, self.axis[walks], length,
            self.local[walks + self.size * started], self.patches[walks + self.size * started],
            np.where(started, self.cos_limit1[walks], self.cos_limit0[walks]), prefer,
            speculate=len(walks) * self.patches.shape[1] <= SPECULATE_PATCHES)
        self._advance(walks, point, choice[0], choice[1], choice[3])

    def _advance(self, walks, point, new_point, new_dir, new_dobs) -> None:
        """Record the chosen points and apply the collision, orbit and stall tests."""
        self.steps[walks] += 1
        self.chosen[walks] += 1
        self.min_d_obs[walks] = np.minimum(self.min_d_obs[walks], new_dobs)
        hit = new_dobs <= 0.0
        if np.count_nonzero(hit):
            self._append(walks[hit], new_point[hit])
            self._stop(walks[hit], PlanStatus.COLLISION, [
                _COLLIDING % s for s in self.steps[walks[hit]]])
            keep = ~hit
            walks, point = walks[keep], point[keep]
            new_point, new_dir = new_point[keep], new_dir[keep]
            if not len(walks):
                return
        step_vector = new_point - point
        step_length = _norms(step_vector)
        self.travelled[walks] += step_length
        heading = step_vector / np.maximum(step_length, 1e-12)[:, None]
        distance = _norms(self.target[walks] - new_point)
        turning = self.has_heading[walks] & (distance < self.near_radius)
        if np.count_nonzero(turning):
            cosine = np.einsum('jk,jk->j', heading[turning], self.heading[walks[turning]])
            self.turned[walks[turning]] += np.arccos(np.clip(cosine, -1.0, 1.0))
        self.heading[walks], self.has_heading[walks] = heading, True
        self.point[walks], self.axis[walks], self.started[walks] = new_point, new_dir, True
        self._append(walks, new_point)
        orbit = self.turned[walks] > 2.0 * math.pi
        if np.count_nonzero(orbit):
            self._stop(walks[orbit], PlanStatus.ORBITING, [
                _CIRCLED % (self.near_radius, d) for d in distance[orbit]])
        if self.bound is not None:
            self._raise_psi_low(walks)
        progress = distance < self.best_distance[walks] - 1e-9
        self.best_distance[walks[progress]] = distance[progress]
        self.since[walks] = np.where(progress, 0, self.since[walks] + 1)
        stall = self.active[walks] & (self.since[walks] > self.patience[walks])
        if np.count_nonzero(stall):
            near = self.best_distance[walks] < self.near_radius
            for status, mask in ((PlanStatus.ORBITING, stall & near),
                                 (PlanStatus.LOCAL_MINIMUM, stall & ~near)):
                text = _STALLED[status]
                if np.count_nonzero(mask):
                    self._stop(walks[mask], status, [
                        text % (s, d) for s, d in zip(self.since[walks[mask]], distance[mask])])

    def _raise_psi_low(self, walks: np.ndarray) -> None:
        """Raise psi_low of ``walks`` by the vertex event their last step fixed."""
        forward = self.forward[walks]
        psi = _fixed_vertex_events(self._buffer[walks], self._count[walks], forward,
                                   self.next_event[walks], self.cfg.link_length)
        found = ~np.isnan(psi)
        if np.count_nonzero(found):
            self.psi_low[walks[found]] = np.maximum(self.psi_low[walks[found]], psi[found])
            self.next_event[walks[found & forward]] += 1

    def outcome(self, w: int) -> _WalkOutcome:
        """Return the :class:`_WalkOutcome` of walk ``w`` (so far, while it is active)."""
        return _WalkOutcome(self._buffer[w, :self._count[w]].copy(), self.status[w],
                            self.reason[w], int(self.steps[w]), bool(self.final_ok[w]),
                            [float(self.n[w])] * int(self.chosen[w]), self.psi_max,
                            bool(self.pruned[w]))

    def outcomes(self) -> List[_WalkOutcome]:
        """Return one :class:`_WalkOutcome` per walk, in the order of the specs."""
        return [self.outcome(w) for w in range(self.size)]


class _VariableStepBatch:
    """MPE-MDA-VS walks run in lockstep: one ``scene.distance`` call per lockstep round.

    Each walk is a :class:`_VariableStepWalk` run as a search generator
    (:meth:`_Walk.walk_steps`): its code is the single walk's, so the statuses, reasons,
    steps, chosen n and points are those of the walk run alone. A round answers the
    pending request of every unfinished walk (a phase of its step: the potential here, the
    grid, refinement, segment checks of its caps, the look-ahead) together: the point
    requests with one ``scene.distance`` call over all their points and one potential
    evaluation, the ``'search'`` requests as one :func:`_search_caps_steps` over all their
    caps (:meth:`_search_together`) and the ``'ahead'`` ones as one :func:`_ahead_steps`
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
            origin, target, first_axis, exact, junction, forward = _walk_setup(
                problem, variant, n)
            walk = _VariableStepWalk(problem, origin, target, walk_cancel, n)
            walk.junction_angle = junction
            walk.speculate = len(specs) == 1
            walk.bound = bound
            self.walks.append(walk)
            self.forward.append(forward)
            self._setups.append((first_axis, exact))

    def run(self, on_end=None) -> None:
        """Run every walk to its end (class docstring).

        ``on_end(walks)``, when given, is called after every round with the walks
        (indices) that ended in it, before the next round.
        """
        if self.cancel is not None:
            self._cancelled = bool(self.cancel())
        pending = []                # (index, walk, generator, request)
        ended = []
        for k, (walk, (first_axis, exact)) in enumerate(zip(self.walks, self._setups)):
            steps = walk.walk_steps(first_axis, exact)
            request = _advance_search(steps, None)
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
                request = _advance_search(steps, reply)
                if request is not None:
                    still.append((number, walk, steps, request))
                else:
                    ended.append(number)
            pending = still
            if self.walks and self.walks[0].bound is not None:
                self._raise_psi_low([item[0] for item in pending])
            if ended and on_end is not None:
                on_end(np.array(ended))

    def _raise_psi_low(self, numbers) -> None:
        """Raise ``psi_low`` of the walks ``numbers`` by the vertex event their step fixed.

        As :meth:`_EqualStepBatch._raise_psi_low`, for the walks that chose a point since
        the last round, all in one :func:`_fixed_vertex_events` call; the walk's bound test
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
        psi = _fixed_vertex_events(polylines, counts, np.array([f for _, f in rows]),
                                   np.array([walk.next_event for walk, _ in rows]),
                                   self.cfg.link_length)
        for (walk, forward), value in zip(rows, psi.tolist()):
            if value == value:                  # not nan: a pair was fixed
                walk.psi_low = max(walk.psi_low, value)
                walk.next_event += forward

    def _answer(self, requests, targets) -> list:
        """Answer the 'eval' and 'dist' requests of a round with one distance call.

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
            energy, _ = _energy_of(flat[index], d_all[index], repeated, cfg.aim_distance,
                                   cfg.potential_join)
            start = 0
            for j in evals:
                k = plain[j]
                replies[k] = (energy[start:start + sizes[j]].reshape(replies[k].shape),
                              replies[k])
                start += sizes[j]
        return replies

    def _row_evaluator(self, targets: np.ndarray):
        """Return ``evaluate(points (R, M, 3), rows (R,))`` with the target ``targets[row]``."""
        cfg = self.cfg
        return lambda points, rows: _energy_rows(self.scene, points, targets[rows],
                                                 cfg.aim_distance, cfg.potential_join)

    def _search_together(self, walks, searches) -> list:
        """Run the :func:`_search_caps_steps` of several walks as one search.

        ``searches`` holds each walk's arguments. The search is row by row (every cap's
        choice depends on its own row only), so each walk gets the value of its own
        search: its rows of the joint one.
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
        found = _serve(_search_caps_steps(searches[0][0], *joined, prefer, searches[0][8]),
                       evaluate, self.scene.distance)
        return [tuple(value[offsets[j]:offsets[j + 1]] for value in found)
                for j in range(len(searches))]

    def _ahead_together(self, walks, aheads) -> list:
        """Run the :func:`_ahead_steps` of several walks as one (each group is its own)."""
        counts = [len(args[0]) for args in aheads]
        firsts = np.concatenate([[0], np.cumsum([args[5] for args in aheads])])
        joined = [np.concatenate([args[i] for args in aheads]) for i in range(4)]
        groups = np.concatenate([firsts[j] + args[4] for j, args in enumerate(aheads)])
        targets = np.repeat(np.array([walk.target for walk in walks]), counts, axis=0)

        evaluate = self._row_evaluator(targets)
        found = _serve(_ahead_steps(*joined, groups, int(firsts[-1]), aheads[0][6]),
                       evaluate, self.scene.distance)
        return [found[firsts[j]:firsts[j + 1]] for j in range(len(aheads))]


def _ahead_steps(origins: np.ndarray, axes: np.ndarray, local: np.ndarray,
                 lengths: np.ndarray, groups: np.ndarray, count: int, clearance: float):
    """Return the best step (E, length, free) of each group of caps, or None (``count``,).

    The caps are ``origins[s] + lengths[s] v``, v in ``local[s]`` turned onto ``axes[s]``
    (shapes (S, 3), (S, 3), (S, M, 3), (S,)); ``groups`` (S,) says which of the ``count``
    groups each belongs to. The best point of a group is its free point of least E (its
    point of least E when none is free). A search generator (:func:`_serve`); its
    ``'eval'`` request carries the rows (caps) of its points.
    """
    dirs = selection.rotate_local(local, axes)
    points = origins[:, None, :] + dirs * lengths[:, None, None]
    energy, d_obs = yield 'eval', points, np.arange(len(points))
    free = d_obs > clearance
    out = [None] * count
    for k in np.unique(groups).tolist():
        mine = np.flatnonzero(groups == k)
        e, f = energy[mine].ravel(), free[mine].ravel()
        best = int(np.argmin(np.where(f, e, np.inf) if f.any() else e))
        out[k] = (float(e[best]), float(lengths[mine[best // points.shape[1]]]),
                  bool(f[best]))
    return out


def _advance_search(steps, reply):
    """Send ``reply`` to a search generator; return its next request (None: it ended)."""
    try:
        return steps.send(reply)
    except StopIteration:
        return None


def _closing_masks(point, candidates, target, reach, cos_half, has_junction, cos_junction):
    """Return :meth:`_Walk.closing_mask` for R sets of candidates at once, shape (R, M).

    ``point``, ``target`` (R, 3); ``candidates`` (R, M, 3); per set: ``reach``, the cosine
    of the closing half-angle, whether a junction angle applies and its cosine (R,).
    """
    heading = candidates - point[:, None, :]
    heading /= _norms(heading)[:, :, None]
    delta = target[:, None, :] - candidates
    dist = _norms(delta)
    safe = np.maximum(dist, 1e-12)
    close = dist < 1e-9
    ok = dist <= reach[:, None]
    ok &= (np.einsum('jmk,jmk->jm', delta, heading) / safe >= cos_half[:, None] - 1e-9) | close
    junction = ~has_junction[:, None] | close | \
        (-delta[:, :, 0] / safe >= cos_junction[:, None] - 1e-9)
    return ok & junction


_SEGMENT_T = (np.arange(1, SEGMENT_SAMPLES + 1) / SEGMENT_SAMPLES)[None, None, :, None]


def _segment_samples(origins: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Return the SEGMENT_SAMPLES points (J, S, K, 3) of segments origins[j] -> ends[j, s].

    The samples are at t = 1/K, ..., 1 (the end point included, the origin not).
    """
    start = origins[:, None, None, :]
    return start + _SEGMENT_T * (ends[:, :, None, :] - start)


def _segments_clear_steps(origins: np.ndarray, ends: np.ndarray, clearance: float):
    """Return (J, S) masks of segments origins[j] -> ends[j, s] keeping the clearance.

    A search generator (:func:`_serve`).
    """
    d = yield 'dist', _segment_samples(origins, ends), None
    return (d > clearance).all(axis=2)


def _search_caps(evaluate, scene, clearance: float, origin: np.ndarray, axis: np.ndarray,
                 length: np.ndarray, local: np.ndarray, patch: np.ndarray,
                 cos_limit: np.ndarray, prefer=None, speculate: bool = False):
    """Return :func:`best_on_caps` with one cap (refined, segments checked) for J caps.

    The candidates of all caps are evaluated in one call, then the refinement patches in
    one, then the segment checks in one (and one per fallback round, rare).

    Parameters
    ----------
    evaluate : callable
        ``evaluate(points (R, M, 3), rows (R,)) -> (E, d_obs)``, each (R, M), for the
        points of caps ``rows``.
    scene : Scene
        For the segment checks.
    clearance : float
        As for :func:`best_on_caps`.
    origin, axis : ndarray, shape (J, 3)
        The current point and the cap axis (need not be unit) of each cap.
    length : ndarray, shape (J,)
        Step lengths.
    local, patch : ndarray, shape (J, C + 1, 3) and (J, P, 3)
        The cap's candidate directions and its refinement patches (:func:`_patch_local`)
        about +Z.
    cos_limit : ndarray, shape (J,)
        Cosine of each cap's half-angle (min pi).
    prefer : (ndarray, callable), optional
        Caps with an end-game preference and ``mask(rows, candidates (R, M, 3)) -> (R, M)``.
    speculate : bool
        Evaluate the segment checks with the patches (:func:`_search_caps_steps`).

    Returns
    -------
    tuple of ndarray
        point (J, 3), direction (J, 3), E (J,), d_obs (J,), free (J,) of each choice.
    """
    return _serve(_search_caps_steps(clearance, origin, axis, length, local, patch, cos_limit,
                                     prefer, speculate), evaluate, scene.distance)


def _search_caps_steps(clearance: float, origin: np.ndarray, axis: np.ndarray,
                       length: np.ndarray, local: np.ndarray, patch: np.ndarray,
                       cos_limit: np.ndarray, prefer=None, speculate: bool = False):
    """Return :func:`_search_caps`; a search generator (:func:`_serve`).

    Its ``'eval'`` requests carry the rows (caps) of their points, shape (R, M, 3). With
    ``speculate`` the segment samples towards every patch point and the grid choice ride
    along with the patch evaluation, so that the segment checks need no request of their
    own: the same samples, hence the same choice, one ``scene.distance`` call fewer per
    step (worth it for a few caps, where the calls' fixed cost dominates).
    """
    rows = np.arange(len(origin))
    # 1. The grid candidates of every cap.
    dirs = selection.rotate_local(local, axis)
    points = origin[:, None, :] + dirs * length[:, None, None]
    energy, d_obs = yield 'eval', points, rows
    free = d_obs > clearance
    preferring = np.zeros(len(rows), bool)
    if prefer is not None:
        end = prefer[0][free[prefer[0]].any(axis=1)]
        if len(end):
            preferred = free[end] & prefer[1](end, points[end])
            has = preferred.any(axis=1)
            free[end[has]] = preferred[has]
            preferring[end[has]] = True
    any_free = free.any(axis=1)
    masked = np.where(free | ~any_free[:, None], energy, np.inf)
    best = masked.argmin(axis=1)
    grid_point, grid_dir = points[rows, best], dirs[rows, best]
    grid_energy, grid_free = energy[rows, best], free[rows, best]
    # 2. Refinement patches about the grid choice, inside the cap.
    pdirs = selection.rotate_local(patch, grid_dir)
    unit_axis = axis / _norms(axis)[:, None]
    ok = np.einsum('jmk,jk->jm', pdirs, unit_axis) >= cos_limit[:, None] - 1e-12
    ppoints = origin[:, None, :] + length[:, None, None] * pdirs
    if speculate:
        npatch = ppoints.shape[1]
        ends_all = np.concatenate([ppoints, grid_point[:, None, :]], axis=1)   # (J, P+1, 3)
        samples = _segment_samples(origin, ends_all)                           # (J, P+1, S, 3)
        penergy, pd_obs = yield 'eval', np.concatenate(
            [ppoints, samples.reshape(len(rows), -1, 3)], axis=1), rows
        seg_clear = (pd_obs[:, npatch:].reshape(samples.shape[:3]) > clearance).all(axis=2)
        penergy, pd_obs = penergy[:, :npatch], pd_obs[:, :npatch]
    else:
        penergy, pd_obs = yield 'eval', ppoints, rows
    ok &= (pd_obs > clearance) | ~grid_free[:, None]
    ok &= penergy < grid_energy[:, None]
    pref = np.flatnonzero(preferring & grid_free)
    if len(pref):
        ok[pref] &= prefer[1](pref, ppoints[pref])
    refined = ok.any(axis=1)
    best2 = np.where(ok, penergy, np.inf).argmin(axis=1)
    choice = [np.where(refined[:, None], ppoints[rows, best2], grid_point),
              np.where(refined[:, None], pdirs[rows, best2], grid_dir),
              np.where(refined, penergy[rows, best2], grid_energy),
              np.where(refined, pd_obs[rows, best2], d_obs[rows, best]),
              grid_free.copy()]
    # 3. Segment checks: the refined, then the grid choice, then the next best grid ones.
    check = np.flatnonzero(any_free)
    if len(check):
        if speculate:
            pick = np.where(refined[check], best2[check], npatch)
            clear = np.empty((len(check), 2), bool)
            clear[:, 0], clear[:, 1] = seg_clear[check, pick], seg_clear[check, npatch]
        else:
            ends = np.concatenate([choice[0][check, None], grid_point[check, None]], axis=1)
            clear = yield from _segments_clear_steps(origin[check], ends, clearance)
        grid_only = check[~clear[:, 0] & clear[:, 1]]
        if len(grid_only):
            _take(choice, grid_only, points, dirs, energy, d_obs, best[grid_only])
        fallback = check[~clear[:, 0] & ~clear[:, 1]]
        if len(fallback):
            yield from _fallback_steps(clearance, choice, fallback, origin, points, dirs,
                                       energy, d_obs, masked, best)
    return tuple(choice)


def _take(choice, rows, points, dirs, energy, d_obs, picks) -> None:
    """Set the choice of ``rows`` to their grid candidates ``picks`` (free ones)."""
    choice[0][rows], choice[1][rows] = points[rows, picks], dirs[rows, picks]
    choice[2][rows], choice[3][rows] = energy[rows, picks], d_obs[rows, picks]
    choice[4][rows] = True


def _fallback_steps(clearance, choice, rows, origin, points, dirs, energy, d_obs, masked,
                    best):
    """Take the best grid candidate whose segment is clear (else keep the refined one).

    A search generator (:func:`_serve`).

    The single search checks the next SEGMENT_CHECKS candidates a round; the first round
    here does the same, the second checks all that are left at once: the first clear one
    in the order of increasing E is the same (energies of distinct candidates do not tie).
    """
    masked = masked[rows]
    masked[np.arange(len(rows)), best[rows]] = np.inf
    width = SEGMENT_CHECKS
    while len(rows):
        order = masked.argsort(axis=1)[:, :width]
        finite = np.isfinite(np.take_along_axis(masked, order, axis=1))
        # Rows without a finite candidate left keep the refined choice.
        live = finite.any(axis=1)
        rows, masked, order, finite = rows[live], masked[live], order[live], finite[live]
        if not len(rows):
            return
        used = int(np.max(np.sum(finite, axis=1)))
        order, finite = order[:, :used], finite[:, :used]
        clear = yield from _segments_clear_steps(origin[rows], points[rows[:, None], order],
                                                 clearance)
        clear &= finite
        found = clear.any(axis=1)
        pick = order[np.arange(len(rows)), np.argmax(clear, axis=1)]
        _take(choice, rows[found], points, dirs, energy, d_obs, pick[found])
        lost = ~found
        rows, masked, order = rows[lost], masked[lost], order[lost]
        np.put_along_axis(masked, order, np.inf, axis=1)
        width = masked.shape[1]


@functools.lru_cache(maxsize=1024)
def _patch_local(half_angle: float, count: int) -> np.ndarray:
    """Return the refinement patches of :func:`_refine` about +Z for a cap, (P, 3)."""
    cap_area = 2.0 * math.pi * (1.0 - math.cos(min(half_angle, math.pi)))
    radius = 1.5 * math.sqrt(cap_area / max(count, 1))
    patches = np.vstack([selection.cap_local(radius / 3.0 ** k, REFINE_CANDIDATES)[1:]
                         for k in range(REFINE_ROUNDS)])
    patches.setflags(write=False)   # cached and shared
    return patches


def _walk_setup(problem: PlanningProblem, variant: str, n: float):
    """Return (origin, target, first_axis, exact_first, junction_angle, forward) of a walk.

    ``junction_angle`` is the first point's half-angle for backward walks that end on the
    knee (None otherwise); ``first_axis`` is None for a free first direction (ES3, VS3).
    """
    cfg = problem.config
    forward = variant.endswith('1')
    origin = problem.knee if forward else np.asarray(problem.goal, float)
    if forward:
        target = np.asarray(problem.goal, float)
    else:
        target = problem.knee if cfg.backward_target == 'knee' else \
            np.asarray(problem.start, float)
    junction = None
    if not forward and cfg.backward_target == 'knee':
        junction = float(selection.first_point_angle(n, math.radians(cfg.psi_max_deg)))
    if variant.endswith('1'):
        first_axis, exact = np.array([1.0, 0.0, 0.0]), False
    elif variant.endswith('2'):
        if problem.goal_direction is not None:
            # The goal pose's x axis is the approach direction; planning runs backward.
            first_axis = -np.asarray(problem.goal_direction, float)
        else:
            first_axis = np.asarray(cfg.first_direction, float)
        exact = cfg.first_direction_mode == 'exact'
    else:
        first_axis, exact = None, False
    return np.asarray(origin, float), np.asarray(target, float), first_axis, exact, \
        junction, forward


def _walk_for(problem: PlanningProblem, variant: str, n: Optional[float],
              cancel: Optional[CancelCallback]) -> Tuple[_Walk, bool]:
    """Run one walk alone (ES: :class:`_EqualStepWalk`; VS: the reference of the VS batch)."""
    origin, target, first_axis, exact, junction, forward = _walk_setup(problem, variant, n)
    if variant.startswith('ES'):
        walk = _EqualStepWalk(problem, origin, target, cancel, n, first_axis)
    else:
        walk = _VariableStepWalk(problem, origin, target, cancel, n)
    walk.junction_angle = junction
    walk.run(first_axis, exact_first=exact)
    return walk, forward


def plan_mpemda(problem: PlanningProblem, variant: str, n: Optional[float] = None,
                cancel: Optional[CancelCallback] = None) -> PlanResult:
    """Plan with one MPE-MDA variant (no evaluation; see :func:`mpemda_ros.planners.plan`).

    Parameters
    ----------
    problem : PlanningProblem
        A validated problem.
    variant : str
        ES1, ES2, ES3, VS1, VS2 or VS3.
    n : float, optional
        Small links per link for ES; for VS the first step's n_1 (default
        ``problem.config.n``).
    cancel : callable, optional
        Checked at every step.

    Returns
    -------
    PlanResult
        Status of the search itself; ``path`` is the whole path (partial on failure).
    """
    return plan_mpemda_batch(problem, [(variant, n)], cancel)[0]


def plan_mpemda_batch(problem: PlanningProblem, specs: Sequence[Tuple[str, Optional[float]]],
                      cancel: Optional[CancelCallback] = None, bound=None,
                      on_end=None) -> List[PlanResult]:
    """Plan several (variant, n) at once: the ES ones in lockstep, then the VS ones.

    Each result equals that of :func:`plan_mpemda` for its (variant, n) (the ES walks share
    their ``scene.distance`` calls, see :class:`_EqualStepBatch`, and so do the VS walks,
    see :class:`_VariableStepBatch`), unless a ``bound`` abandons it.

    Parameters
    ----------
    problem : PlanningProblem
        A validated problem.
    specs : sequence of (str, float or None)
        The variants and their n (None: ``problem.config.n``).
    cancel : callable, optional
        Checked once per lockstep step of the ES walks (every unfinished one is then
        CANCELLED), and once per lockstep round of the VS walks (each unfinished one
        then ends CANCELLED at the start of its next step).
    bound : mpemda_ros.evaluation.CompletionBound, optional
        Walks that cannot beat its ``best_J`` any more end NO_PATH before their next
        step, with ``info['pruned'] = True`` (AUTO's early stop).
    on_end : callable, optional
        ``on_end([(index into specs, PlanResult), ...])`` with the raw results of the walks
        that ended in a lockstep step or round, before the next one (where AUTO evaluates
        them and raises ``bound.best_J``). Its time is not part of the ``planning_ms``
        shares.

    Returns
    -------
    list of PlanResult
        In the order of ``specs``; a result's ``planning_ms`` is its share of its batch.
    """
    specs = [(variant, problem.config.n if n is None else float(n)) for variant, n in specs]
    results: List[Optional[PlanResult]] = [None] * len(specs)
    spent = [0.0]           # time inside on_end, kept out of the shares

    def report(indices, make) -> None:
        ready = []
        for w in indices.tolist():
            k, walk, forward = make(w)
            results[k] = _result(problem, specs[k][0], specs[k][1], walk, forward)
            ready.append((k, results[k]))
        if on_end is not None:
            entered = time.perf_counter()
            on_end(ready)
            spent[0] += time.perf_counter() - entered

    def alone(k) -> None:
        # A walk alone: its end tests on plain numbers and its requests answered directly
        # (the same results as in a batch: the batch tests compare the two). With a bound
        # a batch runs it, since the batches raise the walks' psi_low.
        spent[0] = 0.0
        started = time.perf_counter()
        walk, forward = _walk_for(problem, specs[k][0], specs[k][1], cancel)
        report(np.zeros(1, int), lambda w: (k, walk, forward))
        results[k].planning_ms = ((time.perf_counter() - started) - spent[0]) * 1e3

    equal = [k for k, (variant, _) in enumerate(specs) if variant.startswith('ES')]
    if len(equal) == 1 and bound is None:
        alone(equal[0])
    elif equal:
        started = time.perf_counter()
        es_batch = _EqualStepBatch(problem, [specs[k] for k in equal], cancel, bound)
        es_batch.run(lambda ended: report(ended, lambda w: (
            equal[w], es_batch.outcome(w), specs[equal[w]][0].endswith('1'))))
        share = ((time.perf_counter() - started) - spent[0]) * 1e3 / len(equal)
        for k in equal:
            results[k].planning_ms = share
    variable = [k for k, result in enumerate(results) if result is None]
    if len(variable) == 1 and bound is None:
        alone(variable[0])
    elif variable:
        spent[0] = 0.0
        started = time.perf_counter()
        vs_batch = _VariableStepBatch(problem, [specs[k] for k in variable], cancel, bound)
        vs_batch.run(lambda ended: report(ended, lambda w: (
            variable[w], vs_batch.walks[w], vs_batch.forward[w])))
        share = ((time.perf_counter() - started) - spent[0]) * 1e3 / len(variable)
        for k in variable:
            results[k].planning_ms = share
    return results


def _result(problem: PlanningProblem, variant: str, n: float, walk, forward: bool) -> PlanResult:
    """Return the raw PlanResult of a finished walk (a _Walk or a _WalkOutcome)."""
    planned = np.array(walk.points)
    path = assemble_path(problem, planned, forward)
    info = {
        'junction_ok': True, 'final_ok': walk.final_ok, 'forward': forward,
        'discrete_points': len(planned), 'chosen_n': list(walk.chosen_n),
    }
    if getattr(walk, 'pruned', False):
        info['pruned'] = True
    reasons = []
    if walk.status is PlanStatus.SUCCEEDED:
        if forward:
            info['final_ok'] = walk.final_ok
            if not walk.final_ok:
                reasons.append('the closing segment to the goal leaves the selection range')
        else:
            # Backward: the closing segment is the junction with the straight feed.
            info['junction_ok'] = _junction_ok(problem, path, n, walk)
            info['final_ok'] = True
            if not info['junction_ok']:
                reasons.append('the junction with the straight feed at the knee leaves the '
                               'selection range')
    return PlanResult(status=walk.status, reason=walk.reason or '; '.join(reasons),
                      variant=variant, n=n, path=path, steps=walk.steps, info=info)


def _junction_ok(problem: PlanningProblem, path: np.ndarray, n: Optional[float],
                 walk: _Walk) -> bool:
    """Return whether the first planned segment after the knee is within the first range."""
    knee = problem.knee
    index = int(np.argmin(np.linalg.norm(path - knee, axis=1)))
    if index + 1 >= len(path):
        return True
    delta = path[index + 1] - knee
    norm = np.linalg.norm(delta)
    if norm < 1e-12:
        return True
    n_first = n if n is not None else 1.0
    limit = float(selection.first_point_angle(n_first, walk.psi_max))
    return float(delta[0] / norm) >= math.cos(limit) - 1e-9
