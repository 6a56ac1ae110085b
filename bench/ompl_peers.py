"""
OMPL RRTConnect and BIT* as reference planners, shared by bench_peers and bench_scenes.

The planned part of a problem runs from the end of its straight feed (the knee) to its goal,
in RealVectorStateSpace(3) over the free box :func:`space_bounds`. A state is valid when
our exact ``scene.distance(state) > c`` (c: the clearance margin of the run, at least the
paper's 0.6). A motion is checked by sphere tracing on that exact distance
(:class:`SphereTracingValidator`), not by samples at a fixed resolution: d_obs is
1-Lipschitz, so the ball of radius d - c around a point of the segment holds no point closer
than c to an obstacle, and the trace steps by d - c, from both ends in turn, until the
fronts meet; a motion is invalid as soon as d - c < :data:`SPHERE_EPS`, which also bounds
the step from below (no endless crawl along a surface at distance c). A valid motion thus
keeps d_obs >= c along its whole length, with no sampling gap.

Every solution goes through OMPL's PathSimplifier (simplifyMax, then smoothBSpline, whose
motions the same validator checks); the straight feed from the problem's start point is
prepended and the whole path is evaluated with OUR follow-the-leader metrics
(``common.evaluate``: P_long, max psi over the motion, min d_obs
along all segments, J of Eq. 8).
"""

import time
from typing import Optional, Sequence

import numpy as np

#: Smallest step of the sphere trace (m): a motion on which d - c < SPHERE_EPS at a traced
#: point is invalid, so a trace takes at most length / SPHERE_EPS steps. 1 mm: a check at
#: most 1 mm stricter than d_obs >= c; the simplifier's taut paths graze the margin, where
#: the trace crawls, and 1e-6 m made simplifyMax + smoothBSpline take about 1.6x as long on
#: the paper problem (about 1.8x the distance evaluations) for the same paths.
SPHERE_EPS = 1e-3
#: The free box reaches this far beyond the goal along +X (the paper's box ends at x = 21).
X_BEYOND_GOAL = 1.0
#: Half-width of the box around the knee and goal on an axis that no wall bounds.
OPEN_MARGIN = 10.0
#: Planners by table name.
PLANNERS = ('RRTConnect', 'BITstar')


def modules():
    """Return (base, geometric, util) of OMPL, or None when it is not installed."""
    try:
        from ompl import base as ob, geometric as og, util as ou
    except ImportError:
        return None
    return ob, og, ou


def version() -> str:
    """Return the version of the installed OMPL distribution ('' when absent)."""
    try:
        from importlib import metadata
        return metadata.version('ompl')
    except Exception:  # noqa: B902  any failure means: unknown
        return ''


def quiet(ou, seed: Optional[int] = None) -> None:
    """
    Silence OMPL's log and seed its RNG once (``RNG.setSeed``).

    Its errors too: a start or goal within the clearance margin (RRTConnect's 'start tree
    could not be initialized') is a result, a run without a path.
    """
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    if seed is not None:
        ou.RNG.setSeed(int(seed))


def space_bounds(problem) -> tuple:
    """
    Return the free box ((x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi)) of a problem.

    X runs from the knee (or the goal, if behind it) to :data:`X_BEYOND_GOAL` past the
    farther of the two; Y and Z span the knee and the goal :data:`OPEN_MARGIN` either side,
    cut by the axis-aligned walls. The paper's scene gives x in [7, 21], y in [-4, 6],
    z in [-3, 4].
    """
    knee = np.asarray(problem.knee, float)
    goal = np.asarray(problem.goal, float)
    low = np.minimum(knee, goal) - OPEN_MARGIN
    high = np.maximum(knee, goal) + OPEN_MARGIN
    low[0] = min(knee[0], goal[0])
    high[0] = max(knee[0], goal[0]) + X_BEYOND_GOAL
    for wall in problem.scene.walls:
        normal = np.asarray(wall.normal, float)
        axis = int(np.argmax(np.abs(normal)))
        if abs(normal[axis]) < 1.0 - 1e-9:
            continue   # only axis-aligned walls cut the box
        at = float(np.asarray(wall.point, float)[axis])
        if normal[axis] > 0:
            low[axis] = max(low[axis], at)
        else:
            high[axis] = min(high[axis], at)
    return tuple((float(a), float(b)) for a, b in zip(low, high))


class Counter:
    """The number of distance evaluations of one OMPL run (validity + motion checks)."""

    def __init__(self) -> None:
        self.state_checks = 0
        self.trace_steps = 0

    @property
    def total(self) -> int:
        """All distance evaluations."""
        return self.state_checks + self.trace_steps


class ValidityChecker:
    """A state is valid when our exact ``scene.distance(state) > clearance``."""

    def __init__(self, scene, clearance: float, counter: Counter) -> None:
        self.scene = scene
        self.clearance = float(clearance)
        self.counter = counter

    def __call__(self, state) -> bool:
        """Return whether the state keeps more than the clearance to every obstacle."""
        self.counter.state_checks += 1
        p = np.array([[state[0], state[1], state[2]]])
        return bool(self.scene.distance(p)[0] > self.clearance)


def trace_segment(distance, a: np.ndarray, b: np.ndarray, clearance: float,
                  eps: float = SPHERE_EPS) -> tuple:
    """
    Sphere-trace the segment a -> b; return (valid, distance evaluations).

    ``distance`` is a 1-Lipschitz lower bound of d_obs (here the exact d_obs). The trace
    advances from both ends in turn: at the current point, with d = ``distance(point)``,
    the motion is invalid when d - clearance < eps, else the ball of radius d - clearance
    around the point is clear and the front moves by that much toward the other front;
    the motion is valid when the fronts meet. Both ends are traced, so a valid motion has
    d_obs >= clearance along its whole length. From both ends, a motion through an
    obstacle near either end is rejected early (OMPL's discrete validator checks the
    middle first for the same reason).
    """
    length = float(np.linalg.norm(b - a))
    direction = (b - a) / length if length > 0.0 else np.zeros(3)
    low, high = 0.0, length     # the fronts from a and from b, as distances from a
    steps = 0
    forward = True
    while True:
        steps += 1
        at = low if forward else high
        step = float(distance((a + at * direction)[None, :])[0]) - clearance
        if step < eps:
            return False, steps
        if forward:
            low += step
        else:
            high -= step
        if low >= high and steps >= 2:
            return True, steps
        forward = not forward


def validator_class(ob):
    """Return the :class:`SphereTracingValidator` class, an ``ob.MotionValidator``."""

    class SphereTracingValidator(ob.MotionValidator):
        """
        OMPL motion check by sphere tracing on the exact distance (:func:`trace_segment`).

        OMPL's binding routes the ``lastValid`` overload to ``checkMotion(s1, s2)``;
        RRTConnect, BIT* and the PathSimplifier steps used here call this one.
        """

        def __init__(self, info, scene, clearance: float, counter: Counter) -> None:
            super().__init__(info)
            self.scene = scene
            self.clearance = float(clearance)
            self.counter = counter

        def checkMotion(self, s1, s2) -> bool:  # noqa: N802  (OMPL's name)
            """Return whether the segment s1 -> s2 keeps d_obs >= clearance throughout."""
            a = np.array([s1[0], s1[1], s1[2]])
            b = np.array([s2[0], s2[1], s2[2]])
            valid, steps = trace_segment(self.scene.distance, a, b, self.clearance)
            self.counter.trace_steps += steps
            return valid

    return SphereTracingValidator


def _states(path) -> np.ndarray:
    """Return the states of an OMPL PathGeometric, shape (K, 3)."""
    return np.array([[path.getState(i)[j] for j in range(3)]
                     for i in range(path.getStateCount())])


class _Run:
    """One OMPL problem set up for a planner and a clearance (state space, checkers)."""

    def __init__(self, mods, problem, planner: str, clearance: float) -> None:
        ob, og, _ou = mods
        self.og = og
        self.space = ob.RealVectorStateSpace(3)
        bounds = ob.RealVectorBounds(3)
        for i, (low, high) in enumerate(space_bounds(problem)):
            bounds.setLow(i, low)
            bounds.setHigh(i, high)
        self.space.setBounds(bounds)
        self.setup = og.SimpleSetup(self.space)
        self.counter = Counter()
        # OMPL keeps C++ references only: hold the Python objects for the run's lifetime.
        self.checker = ValidityChecker(problem.scene, clearance, self.counter)
        self.setup.setStateValidityChecker(self.checker)
        self.info = self.setup.getSpaceInformation()
        self.validator = validator_class(ob)(self.info, problem.scene, clearance, self.counter)
        self.info.setMotionValidator(self.validator)
        start, goal = self.space.allocState(), self.space.allocState()
        for i in range(3):
            start[i], goal[i] = float(problem.knee[i]), float(problem.goal[i])
        self.setup.setStartAndGoalStates(start, goal)
        if planner == 'RRTConnect':
            self.setup.setPlanner(og.RRTConnect(self.info))
        elif planner == 'BITstar':
            self.setup.setPlanner(og.BITstar(self.info))
        else:
            raise ValueError('unknown OMPL planner %r (expected one of %s)' % (
                planner, ', '.join(PLANNERS)))
        self.setup.setup()
        self.start_point = np.asarray(problem.start, float).reshape(1, 3)

    def path_of(self, points: np.ndarray):
        """Return an OMPL PathGeometric through the given states."""
        path = self.og.PathGeometric(self.info)
        for p in points:
            state = self.space.allocState()
            for j in range(3):
                state[j] = float(p[j])
            path.append(state)
        return path

    def simplified(self, path) -> tuple:
        """Simplify a PathGeometric in place; return (whole path (K, 3), simplify ms)."""
        simplifier = self.setup.getPathSimplifier()
        t0 = time.perf_counter()
        simplifier.simplifyMax(path)
        simplifier.smoothBSpline(path)
        ms = (time.perf_counter() - t0) * 1e3
        return np.vstack([self.start_point, _states(path)]), ms


def solve_once(mods, problem, planner: str, clearance: float, budget_s: float,
               checkpoints: Sequence[float] = ()) -> dict:
    """
    Plan once with OMPL (``planner`` 'RRTConnect' or 'BITstar') and simplify the path.

    Returns the OMPL times (ms: solve, simplify, total), the distance evaluations
    (``checks``; ``solve_checks`` for the solve alone) and the whole path (start point
    prepended; None when no exact solution was found). RRTConnect stops at its first
    solution (``budget_s`` caps it), BIT* runs its whole budget.

    ``checkpoints`` (seconds, for BIT*): for each, the best solution BIT* had found by
    then, as the run with that budget would have returned it, simplified: a list under
    ``checkpoints`` of dicts with budget_s, the whole path (None before the first
    solution) and simplify_ms.
    """
    run = _Run(mods, problem, planner, clearance)
    found = {}   # checkpoint -> the states (K, 3) of the best solution at it (None: none)
    stops = sorted(float(b) for b in checkpoints if 0.0 < float(b) < budget_s)
    t0 = time.perf_counter()
    # An anytime planner resumes its search on the next solve(): solving up to each
    # checkpoint in turn returns what a run with that budget would have returned.
    for stop in stops:
        run.setup.solve(max(stop - (time.perf_counter() - t0), 1e-3))
        found[stop] = _states(run.setup.getSolutionPath()) \
            if run.setup.haveExactSolutionPath() else None
    run.setup.solve(max(float(budget_s) - (time.perf_counter() - t0), 1e-3))
    solve_ms = (time.perf_counter() - t0) * 1e3
    out = {'planner': planner, 'clearance': float(clearance), 'budget_s': float(budget_s),
           'solve_ms': solve_ms, 'solve_checks': run.counter.total, 'path': None,
           'simplify_ms': float('nan'), 'total_ms': solve_ms}
    if run.setup.haveExactSolutionPath():
        path = run.setup.getSolutionPath()
        out['raw_length'] = path.length()
        out['path'], out['simplify_ms'] = run.simplified(path)
        out['total_ms'] = solve_ms + out['simplify_ms']
    out['checks'] = run.counter.total
    if checkpoints:
        out['checkpoints'] = _checkpoints(run, found, checkpoints, out)
    return out


def _checkpoints(run: _Run, found: dict, checkpoints: Sequence[float], final: dict) -> list:
    """Return the simplified best solution at every checkpoint (see solve_once)."""
    rows = []
    last = None   # (states, whole path, simplify ms) of the last simplified checkpoint
    for budget in sorted(float(b) for b in checkpoints):
        states = found.get(budget)
        if budget >= final['budget_s']:
            path, ms = final['path'], final['simplify_ms']
        elif states is None:
            path, ms = None, float('nan')
        elif last is not None and np.array_equal(last[0], states):
            path, ms = last[1], last[2]   # no better solution since: the same result
        else:
            path, ms = run.simplified(run.path_of(states))
            last = (states, path, ms)
        rows.append({'budget_s': budget, 'path': path, 'simplify_ms': ms})
    return rows
