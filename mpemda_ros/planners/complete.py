"""
COMPLETE: a best-first lattice search that finds feasible paths where the walks do not.

The MPE-MDA walks of Section III pick one minimum-potential point per selection range and
never go back, so a pocket, a narrow gap or a goal behind a large obstacle defeats them
(paper_notes.md, point 5). This planner searches the same selection ranges with
backtracking: a state lattice (Pivtoraiko and Kelly, "Generating near minimal spanning
control sets for constrained motion planning in discrete state spaces", IROS 2005) searched
by A* (Hart, Nilsson and Raphael 1968) with an analytic expansion to the goal as in hybrid
A* (Dolgov, Thrun, Montemerlo and Diebel, "Practical search techniques in path planning for
autonomous driving", 2008); steering within a bounded turn per step is the discrete form
of bounded-curvature planning (Dubins 1957; Kuffner and LaValle's RRT-Connect for the
random counterpart, 2000).

The step rule
-------------
Every step is a chord of length l in [L, 1.25 L] whose direction turns by at most theta
against the previous one; the first step turns by at most theta against +X, the straight
feed (the junction at the knee obeys the rule), and the last step, onto the goal, obeys it
too. theta is the largest angle below psi_max whose Eq. 9 bound,
2 [theta - asin(sin(theta) / 2)], stays :data:`PSI_MARGIN_DEG` below psi_limit (39.79 deg
for the paper's 40 / 42.5: Eq. 9 at 40 deg gives 42.506, above the limit). With n = 1
(l_1 = L, gamma_1 = psi_max, Eq. 14) Eq. 9 is exact and tight (paper_notes.md, point 4);
a longer chord is an n = 1 step followed by a straight run, and while the path keeps every
segment at least L long a link of the follow-the-leader motion spans at most one vertex,
so the joint deflections stay within Eq. 9 of theta (test_complete checks it against the
evaluated motion of random such paths; the platform must stay on its feed, P_long < the
reach of Eq. 8). Every candidate is still evaluated honestly
(:func:`mpemda_ros.evaluation.evaluate_path`) and discarded when a constraint of Eq. 8
fails (a straight path has P_long = P_min, say); the search then continues.

The lattice
-----------
Positions are ``knee + h (i, j, k)`` with integer i, j, k and h = L / 4 (level 0) or L / 8
(level 1); the steps are the integer vectors u with 4 <= |u| <= 5 (level 0: 264 of them, no
direction farther than 10.3 deg from one of them) or 8 <= |u| <= 10 (level 1: 2066, 4.4 deg),
times h. A state is (position, last step) - a finite set within the reach - and a step's
segment is a function of the state it leads to, so duplicates are exact: a state keeps
the parent of least length found. Children of a state: every step within theta of its
last step (26-32 at level 0) whose segment keeps the clearance.

Search: cost g = planned length from the knee, heuristic = straight distance to the goal
(admissible and consistent), f = g + w heuristic with w = :data:`FIRST_WEIGHT` for the first
feasible path (weighted A*, Pohl 1970: its planned length is at most w times the shortest
of the lattice) and w = 1 in the anytime runs (A*: the shortest). A state is pruned when
``|start - knee| + g + heuristic`` reaches P_max of Eq. 8; a state reached again with a
shorter g is queued again, even after its expansion (so the pruning never loses a path).
At every expanded state the straight connection to the goal is tried (length >= L, within
theta, clear) and queued with its exact cost (an analytic expansion). A segment is clear
when the free balls of d_obs cover it (:func:`segments_clear`, exact: d_obs of
``problem.scene`` is exact and 1-Lipschitz), at c' = clearance + :data:`CLEARANCE_MARGIN`
(the evaluation's min d_obs is a lower bound within half its sampling spacing).

Completeness (precisely): every segment accepted keeps d_obs > c' along its whole length,
and every segment of true clearance above c' + length 2^-(CLEAR_ROUNDS + 1) (7.6e-5 for a
connection of 10, 1.9e-5 for a step of 2.5) is accepted. Hence, with respect to one
lattice level: if there is a sequence of lattice steps from the knee whose turns are at
most theta (the first against +X), whose segments have that clearance, whose last state
connects to the goal by the rule above and whose length is below the reach, the search
returns a path (given the time: the states are finitely many), unless every such path
fails the honest evaluation; when it exhausts the level, no such sequence exists at that
level (the reason says 'exhausted'; then level 1 is searched). Paths that exist only
between lattice points, or need a turn above theta, or a step shorter than L, are not
covered: this is resolution completeness, not completeness.

Anytime
-------
The first feasible path is nearly the shortest at clearance c' (its J of Eq. 8 is small:
the path grazes the obstacles). Until the deadline the search is run again with a larger
clearance, a smaller turn limit or the finer level (:data:`ANYTIME_RUNS`); each run prunes
the states from which no completion can beat the best J so far
(:class:`mpemda_ros.bounds.CompletionBound`, with the smallest d_obs at the points of
the state's own branch) and ends at its first feasible path of a higher J. The best J is
returned: which runs finish depends on the time left, so on the machine's load. (The
J-optimal refinement of :mod:`mpemda_ros.refine` can follow, as for any planner.)

With a committed prefix (``problem.committed``) the lattice is anchored at the junction
(``problem.junction``, the prefix's end) instead of the knee and turned so that its +X is
``problem.junction_direction``: the first step turns by at most theta against the last
committed segment, and ``|start - knee|`` above includes the committed length.

Known limits: a path whose first step must turn by more than theta (up to psi_max) at the
knee is not on the lattice; the first feasible path of a hard scene may take most of a
second (the heuristic ignores the turn limit).

Budget: :func:`plan_complete` checks ``cancel`` before every batch of expansions and the
deadline too, less the duration of the longest batch so far (a batch expands at most :data:`BATCH`
states with at most :data:`BATCH_CHILDREN` children); the search stops
:data:`EVALUATION_RESERVE_S` (plus :data:`BODY_RESERVE_S` when the whole-body clearance is
asked for) before the deadline, and a candidate is evaluated only while that much is left.
"""

import dataclasses
import functools
import heapq
import itertools
import math
import time
from typing import Dict, List, Optional, Tuple

from mpemda_ros import bounds, evaluation, selection
from mpemda_ros.problem import (
    assemble_path, CancelCallback, PathMetrics, PlanningProblem, PlanResult, PlanStatus)
import numpy as np

#: The budget (s) when no deadline is given.
DEFAULT_BUDGET_S = 1.0
#: The turn limit's Eq. 9 bound stays this far below psi_limit (deg).
PSI_MARGIN_DEG = 0.25
#: The search keeps this much more than the required clearance: the evaluation's min d_obs
#: is a lower bound within PATH_SPACING / 2 of the true minimum, so it stays above c.
CLEARANCE_MARGIN = evaluation.PATH_SPACING
#: Lattice levels: steps are integer vectors of norm in [4, 5] * 2^level, times L / 4 / 2^level.
LEVELS = 2
#: The weight of the heuristic in the first run (weighted A*): on 30 random paper-like
#: scenes (test_complete's) 1.3 finds the first feasible path in 22-25 ms (median; 48-57 ms
#: p95) instead of 82 ms (423 ms) with 1.0, on as many scenes, 0.1 longer on average.
FIRST_WEIGHT = 1.3
#: States expanded together (their distances in shared calls), while their children number
#: at most :data:`BATCH_CHILDREN` (one state at least).
BATCH = 8
BATCH_CHILDREN = 320
#: The clearance test of a segment gives up (rejects it) after this many rounds.
CLEAR_ROUNDS = 16
#: A free radius d - c' below this (m) counts as touching the clearance shell.
TRACE_TOLERANCE = 1e-9
#: The search stops this long before the deadline (s), and a candidate path is evaluated only
#: while this much is left: the sweep of a path of ten segments takes 1-5 ms.
EVALUATION_RESERVE_S = 0.01
#: The whole-body clearance of the returned path (``config.body_clearance``, 5-15 ms) is
#: computed only while this much of the budget is left (s); else it stays nan.
BODY_RESERVE_S = 0.02
#: The anytime runs after the first feasible path: (clearance added to c', turn limit as a
#: fraction of the first run's, lattice level), in the order they are tried.
ANYTIME_RUNS = ((0.3, 1.0, 0), (0.2, 0.8, 0), (0.1, 1.0, 1), (0.45, 0.8, 0), (0.1, 0.65, 0),
                (0.3, 0.65, 0), (0.2, 0.8, 1), (0.6, 0.8, 0), (0.2, 0.5, 0), (0.45, 0.5, 0),
                (0.75, 0.8, 0), (0.1, 1.0, 0), (0.3, 0.65, 1), (0.05, 0.8, 1))
#: An anytime run's clearance stays below the clearance of the knee, the goal and the straight
#: feed (no path can have more) by this fraction of the difference.
ANYTIME_CLEARANCE_CAP = 0.9


@dataclasses.dataclass(frozen=True)
class Lattice:
    """
    The steps of one lattice level and which of them may follow which.

    Attributes
    ----------
    spacing : float
        h, the lattice spacing.
    steps : ndarray of int, shape (V, 3)
        The steps in units of h.
    vectors, units : ndarray, shape (V, 3)
        The steps (h times ``steps``) and their unit directions.
    lengths : ndarray, shape (V,)
        The step lengths, in [L, 1.25 L].
    successors : tuple of ndarray of int
        ``successors[v]``: the steps within the turn limit of step v.
    feed : int
        The index of the step L along +X (the straight feed's direction).
    turn : float
        The turn limit theta, radians.

    """

    spacing: float
    steps: np.ndarray
    vectors: np.ndarray
    units: np.ndarray
    lengths: np.ndarray
    successors: Tuple[np.ndarray, ...]
    feed: int
    turn: float


@functools.lru_cache(maxsize=16)
def build_lattice(link_length: float, turn: float, level: int = 0) -> Lattice:
    """
    Return the lattice of one level: steps of length in [L, 1.25 L], turns <= ``turn``.

    Parameters
    ----------
    link_length : float
        L.
    turn : float
        theta, radians, in (0, pi / 2).
    level : int
        0: h = L / 4, steps of norm 4..5 in units of h; 1: h = L / 8, norm 8..10; ...

    """
    scale = 2 ** int(level)
    low, high = 4 * scale, 5 * scale
    grid = np.array(list(itertools.product(range(-high, high + 1), repeat=3)))
    norms = np.sqrt((grid * grid).sum(axis=1))
    steps = grid[(norms >= low) & (norms <= high)]
    spacing = link_length / low
    lengths = np.sqrt((steps * steps).sum(axis=1)) * spacing
    units = steps / np.sqrt((steps * steps).sum(axis=1))[:, None]
    allowed = units @ units.T >= math.cos(turn)
    successors = tuple(np.flatnonzero(row) for row in allowed)
    feed = int(np.flatnonzero((steps[:, 0] == low) & (steps[:, 1] == 0) &
                              (steps[:, 2] == 0))[0])
    for array in (steps, lengths, units):
        array.setflags(write=False)
    return Lattice(spacing=spacing, steps=steps, vectors=steps * spacing, units=units,
                   lengths=lengths, successors=successors, feed=feed, turn=float(turn))


def turn_limit(psi_max_deg: float, psi_limit_deg: float,
               margin_deg: float = PSI_MARGIN_DEG) -> float:
    """
    Return theta (radians): min(psi_max, the angle whose Eq. 9 bound is psi_limit - margin).

    Eq. 9's bound 2 [theta - asin(sin(theta) / 2)] increases with theta on (0, pi / 2), so
    the angle is found by bisection.
    """
    target = math.radians(psi_limit_deg - margin_deg)
    low, high = 0.0, math.pi / 2.0
    for _ in range(60):
        middle = 0.5 * (low + high)
        if selection.joint_deflection_bound(middle) < target:
            low = middle
        else:
            high = middle
    return min(low, math.radians(psi_max_deg))


def segments_clear(scene, a: np.ndarray, b: np.ndarray, da: np.ndarray, db: np.ndarray,
                   clearance: float, rounds: int = CLEAR_ROUNDS) -> np.ndarray:
    """
    Return which segments keep d_obs > ``clearance`` along their whole length, (S,) bool.

    d_obs is exact and 1-Lipschitz: around a point at distance d every point closer than
    d - c is farther than c from the obstacles. A segment is clear once these free balls
    of the points evaluated on it cover it; each round evaluates, in one ``scene.distance``
    call for all segments, the middle of the uncovered part of every uncovered interval
    (sphere tracing from both ends of the interval, then bisection), which halves the
    uncovered part. A segment is rejected as soon as a point of it lies within
    ``clearance`` (up to :data:`TRACE_TOLERANCE`), or when it is still not covered after
    ``rounds`` rounds: that happens only when its clearance is below
    ``clearance + length 2^-(rounds + 1)``.

    Parameters
    ----------
    scene : Scene
        Provides ``distance``.
    a, b : ndarray, shape (S, 3)
        The end points.
    da, db : array_like, shape (S,)
        d_obs at the end points.
    clearance : float
        c.
    rounds : int
        The cap on the rounds of evaluations.

    """
    a = np.asarray(a, float).reshape(-1, 3)
    seg = np.asarray(b, float).reshape(-1, 3) - a
    length = np.sqrt(np.einsum('ij,ij->i', seg, seg))
    reach_a = np.asarray(da, float) - clearance
    reach_b = np.asarray(db, float) - clearance
    clear = (reach_a > TRACE_TOLERANCE) & (reach_b > TRACE_TOLERANCE)
    # The uncovered intervals [t0, t1] (parameters along the segment, in length units),
    # with the free radii r0, r1 at their ends.
    ids = np.flatnonzero(clear & (reach_a + reach_b <= length))
    t0, t1 = np.zeros(len(ids)), length[ids]
    r0, r1 = reach_a[ids], reach_b[ids]
    for _ in range(rounds):
        if not ids.size:
            return clear
        middle = 0.5 * ((t0 + r0) + (t1 - r1))
        points = a[ids] + (middle / length[ids])[:, None] * seg[ids]
        rm = scene.distance(points) - clearance
        clear[ids[rm <= TRACE_TOLERANCE]] = False
        ids = np.concatenate([ids, ids])
        t0, t1 = np.concatenate([t0, middle]), np.concatenate([middle, t1])
        r0, r1 = np.concatenate([r0, rm]), np.concatenate([rm, r1])
        keep = clear[ids] & (r0 + r1 <= t1 - t0)
        ids, t0, t1, r0, r1 = ids[keep], t0[keep], t1[keep], r0[keep], r1[keep]
    clear[ids] = False                # not covered within the rounds: rejected
    return clear


@dataclasses.dataclass
class _Outcome:
    """What one run of the search ended with."""

    status: str                      # 'found', 'exhausted', 'time' or 'cancelled'
    expanded: int = 0
    path: Optional[np.ndarray] = None
    metrics: Optional[PathMetrics] = None
    candidates: int = 0


class _Search:
    """One problem's shared data: end points, reach and the d_obs cache of each level."""

    def __init__(self, problem: PlanningProblem, cancel: Optional[CancelCallback],
                 stop: float) -> None:
        cfg = problem.config
        self.problem = problem
        self.scene = problem.scene
        self.cancel = cancel
        self.stop = stop
        # The lattice's origin: the junction (the knee without a committed prefix), and the
        # rotation that turns the lattice's +X onto the junction direction (None: +X).
        self.knee = np.asarray(problem.junction, float)
        self.rotation = None if problem.committed is None else \
            _rotation_onto(problem.junction_direction)
        self.goal = np.asarray(problem.goal, float)
        self.link_length = float(cfg.robot.link_length)
        self.feed = float(np.linalg.norm(problem.knee - np.asarray(problem.start, float))) + \
            problem.committed_length
        # The planned part must stay below P_max - |start - knee| (strict in Eq. 8).
        self.reach = problem.length_bounds[1] - self.feed
        self.bound = bounds.CompletionBound(problem)
        self.distances: Dict[Tuple[int, int], float] = {}
        self.expanded = 0
        self.slowest = 0.0                    # the longest batch so far (s)
        self.candidates = 0
        self.evaluated = 0

    def distance_at(self, level: int, index: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Return d_obs at lattice points (cached by level and position index), (M,)."""
        cache = self.distances
        out = np.empty(len(index))
        missing = []
        for row, key in enumerate(index.tolist()):
            value = cache.get((level, key))
            if value is None:
                missing.append(row)
            else:
                out[row] = value
        if missing:
            values = self.scene.distance(points[missing])
            out[missing] = values
            for row, value in zip(missing, values.tolist()):
                cache[(level, int(index[row]))] = value
        return out

    def run(self, lattice: Lattice, level: int, clearance: float,
            weight: float = 1.0) -> _Outcome:
        """
        Run A* once on ``lattice`` at clearance c'.

        It ends at its first feasible path whose J beats ``bound.best_J`` (0 before the first
        feasible path: any), when the lattice is exhausted, at the deadline or on cancel.
        The states are expanded in batches of up to :data:`BATCH` of the lowest f (their
        distances in shared ``scene.distance`` calls); a complete path is taken only when
        it is the lowest entry of the queue, so the first one is still the shortest (a
        state improved by another of its batch is queued again: reopening keeps the search
        complete).
        """
        knee, goal, reach = self.knee, self.goal, self.reach
        h = lattice.spacing
        count = len(lattice.steps)
        offset = int(math.ceil(reach / h)) + 2
        width = 2 * offset + 1
        steps, lengths, units = lattice.steps, lattice.lengths, lattice.units
        if self.rotation is not None:
            units = units @ self.rotation.T
        successors = lattice.successors
        cos_turn = math.cos(lattice.turn)
        min_final = self.link_length * (1.0 - 1e-12)
        bound = self.bound
        goal_d = float(self.scene.distance(goal[None])[0])
        frame = LatticeFrame(knee, h, offset, width, count, self.rotation)
        root = frame.key(np.zeros(3, int), lattice.feed)
        best_g = {root: 0.0}
        parent = {root: -1}
        low_d = {root: float(self.distance_at(level, np.array([root // count]), knee[None])[0])}
        tie = itertools.count()
        start_h = float(np.linalg.norm(goal - knee))
        heap = [(weight * start_h, start_h, next(tie), root, 0.0, False)]
        outcome = _Outcome('exhausted')
        while heap:
            now = time.perf_counter()
            if now + self.slowest > self.stop:
                outcome.status = 'time'
                break
            if self.cancel is not None and self.cancel():
                outcome.status = 'cancelled'
                break
            if heap[0][5]:
                _, _, _, key, _, _ = heapq.heappop(heap)
                self.candidates += 1
                outcome.candidates += 1
                if time.perf_counter() > self.stop - EVALUATION_RESERVE_S:
                    outcome.status = 'time'
                    break
                path = assemble_path(self.problem, np.vstack(
                    [frame.position(k // count) for k in _chain(key, parent)] + [goal[None]]),
                    True)
                metrics = evaluation.evaluate_path(self.problem, path)
                self.evaluated += 1
                if metrics.feasible and metrics.J > bound.best_J:
                    outcome.status, outcome.path, outcome.metrics = 'found', path, metrics
                    break
                continue
            batch, batch_g, children = [], [], 0
            while heap and len(batch) < BATCH and not heap[0][5]:
                key = heap[0][3]
                more = len(successors[key % count])
                if batch and children + more > BATCH_CHILDREN:
                    break
                _, _, _, key, g, _ = heapq.heappop(heap)
                if g <= best_g[key]:          # else stale: the state has a shorter g now
                    batch.append(key)
                    batch_g.append(g)
                    children += more
            if not batch:
                continue
            self.expanded += len(batch)
            outcome.expanded += len(batch)
            keys = np.array(batch)
            g = np.array(batch_g)
            v = keys % count
            index = keys // count
            p = frame.position(index)
            p_int = frame.coordinates(index)
            d_p = self.distance_at(level, index, p)
            mind = np.array([low_d[k] for k in batch])
            # The analytic expansion: the straight connection of each state to the goal.
            to_goal = goal - p
            dist = np.sqrt(np.einsum('ij,ij->i', to_goal, to_goal))
            final = (dist >= min_final) & (g + dist < reach) & \
                (np.einsum('ij,ij->i', units[v], to_goal) >= cos_turn * dist)
            final &= ~bound.hopeless(g, dist, np.minimum(mind, goal_d))
            # The children: every step within the turn limit.
            rows = [np.full(len(successors[w]), r) for r, w in enumerate(v.tolist())]
            owner = np.concatenate(rows)
            succ = np.concatenate([successors[w] for w in v.tolist()])
            q_int = p_int[owner] + steps[succ]
            cost = g[owner] + lengths[succ]
            q = frame.at(q_int)
            rest = np.sqrt(((goal - q) ** 2).sum(axis=1))
            keep = cost + rest < reach
            owner, succ, q_int, cost, q, rest = owner[keep], succ[keep], q_int[keep], \
                cost[keep], q[keep], rest[keep]
            q_index = frame.index(q_int)
            child_keys = q_index * count + succ
            fresh = np.array([c < best_g.get(k, math.inf)
                              for k, c in zip(child_keys.tolist(), cost.tolist())], bool)
            owner, succ, q, cost, rest, q_index, child_keys = owner[fresh], succ[fresh], \
                q[fresh], cost[fresh], rest[fresh], q_index[fresh], child_keys[fresh]
            d_q = self.distance_at(level, q_index, q)
            child_mind = np.minimum(mind[owner], d_q)
            ok = (d_q > clearance) & ~bound.hopeless(cost, rest, child_mind)
            owner, q, cost, rest, d_q, child_keys, child_mind = owner[ok], q[ok], cost[ok], \
                rest[ok], d_q[ok], child_keys[ok], child_mind[ok]
            ends = np.flatnonzero(final)
            clear = segments_clear(
                self.scene, np.concatenate([p[owner], p[ends]]),
                np.concatenate([q, np.broadcast_to(goal, (len(ends), 3))]),
                np.concatenate([d_p[owner], d_p[ends]]),
                np.concatenate([d_q, np.full(len(ends), goal_d)]), clearance)
            for row in np.flatnonzero(clear[len(q):]).tolist():
                r = int(ends[row])
                total = float(g[r] + dist[r])
                heapq.heappush(heap, (total, 0.0, next(tie), batch[r], total, True))
            for row in np.flatnonzero(clear[:len(q)]).tolist():
                child = int(child_keys[row])
                g_child = float(cost[row])
                if g_child >= best_g.get(child, math.inf):
                    continue                  # a shorter parent in the same batch
                best_g[child] = g_child
                parent[child] = batch[owner[row]]
                low_d[child] = float(child_mind[row])
                h_child = float(rest[row])
                heapq.heappush(heap, (g_child + weight * h_child, h_child, next(tie), child,
                                      g_child, False))
            self.slowest = max(self.slowest, time.perf_counter() - now)
        return outcome


def _chain(key: int, parent: Dict[int, int]) -> List[int]:
    """Return the states from the root to ``key``."""
    chain = []
    while key >= 0:
        chain.append(key)
        key = parent[key]
    return chain[::-1]


class LatticeFrame:
    """
    Integer lattice coordinates, position indices and state keys of one search.

    A position ``knee + h (i, j, k)`` with |i|, |j|, |k| < ``offset`` has the index
    ``((i + offset) width + j + offset) width + k + offset``; a state (position, step v)
    has the key ``index * count + v``. With a ``rotation`` R (3, 3) the position is
    ``knee + R h (i, j, k)`` (a lattice turned onto a committed prefix's direction).
    """

    def __init__(self, knee: np.ndarray, spacing: float, offset: int, width: int,
                 count: int, rotation: Optional[np.ndarray] = None) -> None:
        self.knee, self.spacing, self.offset = knee, spacing, offset
        self.width, self.count = width, count
        self.rotation = rotation

    def key(self, ijk: np.ndarray, step: int) -> int:
        """Return the key of the state at lattice coordinates ``ijk`` (3,) after ``step``."""
        return int(self.index(np.asarray(ijk)[None] + self.offset)[0]) * self.count + step

    def index(self, shifted: np.ndarray) -> np.ndarray:
        """Return the position indices of shifted coordinates (i + offset, ...), (M,)."""
        return (shifted[:, 0] * self.width + shifted[:, 1]) * self.width + shifted[:, 2]

    def coordinates(self, index: np.ndarray) -> np.ndarray:
        """Return the lattice coordinates plus ``offset``, (M, 3), of position indices (M,)."""
        w = self.width
        return np.column_stack([index // (w * w), (index // w) % w, index % w])

    def at(self, shifted: np.ndarray) -> np.ndarray:
        """Return the points (M, 3) of shifted coordinates (M, 3)."""
        if self.rotation is not None:
            return self.knee + (self.spacing * (shifted - self.offset)) @ self.rotation.T
        return self.knee + self.spacing * (shifted - self.offset)

    def position(self, index) -> np.ndarray:
        """Return the points (M, 3) of position indices (M,) (a scalar gives (1, 3))."""
        return self.at(self.coordinates(np.atleast_1d(np.asarray(index))))


def _result(status: PlanStatus, reason: str, started: float, search: Optional[_Search],
            info: dict, path: Optional[np.ndarray] = None,
            metrics: Optional[PathMetrics] = None) -> PlanResult:
    expanded = search.expanded if search is not None else 0
    info = dict(info, expanded=expanded, stage='complete')
    if search is not None:
        info.update(candidates=search.candidates, evaluated=search.evaluated)
    return PlanResult(status=status, reason=reason, variant='COMPLETE', n=None,
                      path=np.zeros((0, 3)) if path is None else path, metrics=metrics,
                      planning_ms=(time.perf_counter() - started) * 1e3, steps=expanded,
                      info=info)


def _rotation_onto(direction: np.ndarray) -> np.ndarray:
    """Return a rotation (3, 3) that turns +X onto the unit ``direction``."""
    frame = selection.frame_from_axis(direction)          # third column: direction
    return frame[:, [2, 0, 1]]                            # a cyclic permutation: det +1


def _quick_reason(problem: PlanningProblem, clearance: float) -> Optional[str]:
    """Return why no path can exist (checked before the search), or None."""
    if problem.committed is not None:
        return _quick_prefix_reason(problem, clearance)
    scene = problem.scene
    start = np.asarray(problem.start, float)
    knee = problem.knee
    goal = np.asarray(problem.goal, float)
    low, high = problem.length_bounds
    feed = float(np.linalg.norm(knee - start))
    if low >= high or feed + float(np.linalg.norm(goal - knee)) >= high:
        return 'the goal lies beyond the feed reach P_max = %.3f' % high
    ends = scene.distance(np.vstack([start, knee, goal]))
    if ends[2] <= clearance:
        return 'the goal lies within the search clearance (d_obs %.3f <= %.3f)' % (
            ends[2], clearance)
    if feed > 0.0 and not segments_clear(scene, start[None], knee[None], ends[:1], ends[1:2],
                                         clearance)[0]:
        return 'the straight feed does not keep the search clearance %.3f' % clearance
    if ends[1] <= clearance:
        return 'the knee lies within the search clearance (d_obs %.3f <= %.3f)' % (
            ends[1], clearance)
    return None


def _quick_prefix_reason(problem: PlanningProblem, clearance: float) -> Optional[str]:
    """Return :func:`_quick_reason` of a problem with a committed prefix."""
    scene = problem.scene
    prefix = problem.prefix
    junction = problem.junction
    goal = np.asarray(problem.goal, float)
    low, high = problem.length_bounds
    if low >= high or problem.prefix_length + float(np.linalg.norm(goal - junction)) >= high:
        return 'the goal lies beyond the feed reach P_max = %.3f' % high
    ends = scene.distance(np.vstack([prefix, goal[None, :]]))
    if ends[-1] <= clearance:
        return 'the goal lies within the search clearance (d_obs %.3f <= %.3f)' % (
            ends[-1], clearance)
    # The prefix is fixed: it needs the required clearance, not the search's margin.
    required = float(problem.config.robot.clearance)
    if len(prefix) >= 2 and not np.all(segments_clear(scene, prefix[:-1], prefix[1:],
                                                      ends[:-2], ends[1:-1], required)):
        return 'the committed prefix does not keep the clearance %.3f' % required
    if ends[-2] <= clearance:
        return 'the end of the committed prefix lies within the search clearance ' \
            '(d_obs %.3f <= %.3f)' % (ends[-2], clearance)
    return None


def plan_complete(problem: PlanningProblem, cancel: Optional[CancelCallback] = None,
                  deadline: Optional[float] = None, *, anytime: bool = True) -> PlanResult:
    """
    Search the lattice of selection ranges for a feasible path, then improve J.

    Parameters
    ----------
    problem : PlanningProblem
        The request (validated here: an invalid one gives INVALID_INPUT).
    cancel : callable, optional
        Returns True to stop (CANCELLED); called before every batch of expansions (at
        most :data:`BATCH` states, one scene query per round of their clearance tests).
    deadline : float, optional
        Absolute ``time.perf_counter()`` value to return by; default: now +
        :data:`DEFAULT_BUDGET_S`.
    anytime : bool
        After the first feasible path, keep searching for a higher J until the deadline
        (default); False returns the first one, whose planned length is within
        :data:`FIRST_WEIGHT` times the shortest of the lattice.

    Returns
    -------
    PlanResult
        SUCCEEDED with the feasible path of highest J found (evaluated honestly, Eq. 8),
        NO_PATH (the lattice exhausted, or the budget spent, with the counts), CANCELLED or
        INVALID_INPUT; ``variant='COMPLETE'``; ``info`` holds ``first_feasible_ms``,
        ``expanded``, ``stage='complete'``, the runs made and the lattice level.

    """
    started = time.perf_counter()
    if deadline is None:
        deadline = started + DEFAULT_BUDGET_S
    try:
        reason = problem.validate()
    except (AttributeError, TypeError, ValueError) as error:
        reason = 'invalid problem: %s' % error
    if reason:
        return _result(PlanStatus.INVALID_INPUT, reason, started, None,
                       {'first_feasible_ms': None})
    cfg = problem.config
    clearance = float(cfg.robot.clearance) + CLEARANCE_MARGIN
    info: dict = {'first_feasible_ms': None, 'runs': []}
    try:
        quick = _quick_reason(problem, clearance)
    except (AttributeError, TypeError, ValueError) as error:
        return _result(PlanStatus.INVALID_INPUT, 'invalid scene: %s' % error, started, None,
                       info)
    if quick:
        return _result(PlanStatus.NO_PATH, 'no feasible path: %s' % quick, started, None, info)
    reserve = EVALUATION_RESERVE_S + (BODY_RESERVE_S if cfg.body_clearance else 0.0)
    search = _Search(problem, cancel, deadline - reserve)
    turn = turn_limit(cfg.robot.psi_max_deg, cfg.robot.psi_limit_deg)
    info['turn_deg'] = math.degrees(turn)
    best: Optional[_Outcome] = None
    level = 0
    exhausted: List[int] = []

    def run(run_level: int, run_clearance: float, run_turn: float,
            weight: float = 1.0) -> _Outcome:
        """Search the lattice of ``run_turn`` at ``run_level`` once and record the run."""
        lattice = build_lattice(float(cfg.robot.link_length), run_turn, run_level)
        outcome = search.run(lattice, run_level, run_clearance, weight)
        info['runs'].append(_run_info(run_level, run_clearance, run_turn, outcome))
        return outcome

    def cancelled() -> PlanResult:
        return _result(PlanStatus.CANCELLED, 'cancelled by the caller after %d expansions'
                       % search.expanded, started, search, info)

    for level in range(LEVELS):
        outcome = run(level, clearance, turn, FIRST_WEIGHT)
        if outcome.status == 'cancelled':
            return cancelled()
        if outcome.status == 'found':
            best = outcome
            info['first_feasible_ms'] = (time.perf_counter() - started) * 1e3
            break
        if outcome.status == 'time':
            break
        exhausted.append(level)
    if best is None:
        if len(exhausted) == LEVELS:
            reason = 'no feasible path on the lattice: the search exhausted its %d levels ' \
                '(%d nodes expanded, %d candidates evaluated)' % (
                    LEVELS, search.expanded, search.evaluated)
        else:
            reason = 'no feasible path found within the budget: %d nodes expanded, %d ' \
                'candidates evaluated, lattice levels exhausted: %s' % (
                    search.expanded, search.evaluated, exhausted or 'none')
        return _result(PlanStatus.NO_PATH, reason, started, search, info)
    info['first_feasible_P_long'] = best.metrics.P_long
    search.bound.best_J = best.metrics.J
    # Every path passes the knee and the goal and holds the straight feed (and the
    # committed prefix).
    fixed = np.vstack([problem.start, problem.knee]) if problem.committed is None else \
        problem.prefix
    ends = np.vstack([fixed, np.asarray(problem.goal, float)[None, :]])
    cap = min(float(np.min(problem.scene.distance(ends))),
              evaluation.path_min_distance(problem.scene, fixed))
    done = {(round(clearance, 9), round(turn, 9), level)}
    for extra, scale, run_level in ANYTIME_RUNS if anytime else ():
        if time.perf_counter() > search.stop:
            break
        run_clearance = clearance + max(0.0, min(extra, ANYTIME_CLEARANCE_CAP *
                                                 (cap - clearance)))
        run_turn = turn * scale
        if (round(run_clearance, 9), round(run_turn, 9), run_level) in done:
            continue
        done.add((round(run_clearance, 9), round(run_turn, 9), run_level))
        outcome = run(run_level, run_clearance, run_turn)
        if outcome.status == 'cancelled':
            return cancelled()
        if outcome.status == 'found':
            best = outcome
            search.bound.best_J = best.metrics.J
        if outcome.status == 'time':
            break
    metrics = best.metrics
    if cfg.body_clearance and deadline - time.perf_counter() > BODY_RESERVE_S:
        metrics = evaluation.evaluate_path(problem, best.path, body=True)
    info['level'] = level              # the level of the first feasible path
    return _result(PlanStatus.SUCCEEDED, '', started, search, info, best.path, metrics)


def _run_info(level: int, clearance: float, turn: float, outcome: _Outcome) -> dict:
    return {'level': level, 'clearance': clearance, 'turn_deg': math.degrees(turn),
            'status': outcome.status, 'expanded': outcome.expanded,
            'J': None if outcome.metrics is None else outcome.metrics.J}
