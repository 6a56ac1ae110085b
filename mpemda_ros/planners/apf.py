"""
The four artificial-potential-field (APF) baselines of Section IV (Table 4, Fig. 10-12).

All four treat the tip as a point robot that starts at the end of the straight feed
(``problem.knee``, (7, 0, 0) in the paper) and is attracted to the goal in 3D; the
returned path is ``assemble_path(problem, points, True)`` (start -> knee -> points), like
the MPE-MDA planners, and its honest evaluation is left to
:func:`mpemda_ros.pipeline.plan`.

With a committed prefix (``problem.committed``) the tip starts at the junction
(``problem.junction``, the prefix's end) instead of the knee, and the junction obeys the
widest selection range, psi_max (n = 1) about ``problem.junction_direction``: the descents
turn their steps into that cone until they are ``output_spacing`` from the junction (so
the first vertex of the thinned path lies in it), APF4's edges from the root and its
shortcuts from the root stay in it, and a path whose first planned segment still leaves
it ends LIMIT_VIOLATED. Without a prefix nothing changes (the paper's baselines).

=======  ===========================================================================
APF1     Classic attractive/repulsive APF (Khatib 1986), fixed-step gradient descent.
APF2     Distance-corrected repulsion of Fan et al. [17] (the repulsive potential times
         ``(rho_g / rho_0)^n_f``, rho_g = |p - goal|) and their regular-hexagon-guided
         escape from local minima.
APF3     Classic APF with the backtracking-filling escape of Wu et al. [15]: a local
         minimum is filled (a Gaussian bump is added to the potential, with a memory of
         the minima already filled), the walk backtracks and continues.
APF4     APF-guided random tree as in Wang et al. [18] / Wu et al. [19] (APF + RRT):
         biased sampling (goal bias), each extension steered along the sum of the unit
         direction to the sample and the unit APF force, segments collision checked with
         the clearance, a fixed RNG seed and a bounded number of iterations; the tree path
         is shortcut.
=======  ===========================================================================

Classic field (APF1, and the field of APF3 and of APF4's steering)::

    U_att = 1/2 k_att |p - g|^2                      F_att = -k_att (p - g)
    U_rep = 1/2 k_rep (1/d - 1/d0)^2   (d < d0)       F_rep = k_rep (1/d - 1/d0) / d^2 grad d

with d = d_obs = ``scene.distance`` (walls included) and its gradient by central finite
differences (:func:`distance_gradient`, the 6 offset points of every query point in one
call). The gains are the textbook ones, fixed by a rule rather than fitted to the scene
(:class:`ApfParams`): k_att = 1; influence distance d0 = 2.5, the range of the paper's own
repulsive potential (the sections of Eq. 7 end at d = 2.5, beyond which E_obs = d); k_rep
such that at the planners' clearance c (0.6) the repulsion balances the attraction at the
start, k_rep = k_att |knee - g| c^2 / (1/c - 1/d0) (3.7 on the paper scene). On the paper
scene the goal lies 2.08 from Obs2, inside that range, so the classic field has its
minimum beside the goal: APF1 locks there (the goal-non-reachable local minimum that Fan et
al. [17] correct, and APF2 reaches the goal); with d0 = 2 it would slide to the goal.

Walk (APF1-3): p_{k+1} = p_k + s F / |F| with a fixed step s = 0.05 (fixed-step gradient
descent; the step length is fixed, not the gain, so that the walk cannot jump through an
obstacle). It ends

* SUCCEEDED when the goal is within one step (the goal is appended);
* LOCAL_MINIMUM on a stall: net displacement over the last ``stall_window`` steps below
  ``stall_ratio`` of their length, or a revisit (the point comes back within half a step
  of a point visited two or more steps earlier: the two-cycle of a fixed-step descent
  around an equilibrium), or |F| = 0, or the step cap; the reason gives the lock point and
  its distances to the goal and to the nearest obstacle. The path then ends at the lock
  point (the oscillation around it is cut);
* ORBITING when the stalled window winds once around the goal;
* COLLISION when a step ends in an obstacle; CANCELLED when ``cancel()`` returns True
  (checked at every step and every tree iteration).

APF2 and APF3 escape a stall and continue, at most ``max_escapes`` times; APF4 ends with
NO_PATH when its iteration budget runs out. The escape moves of APF2 and the tree edges of
APF4 are collision checked on their segments. The returned points are thinned to a vertex
spacing of at least ``output_spacing`` (0.1, two steps: it removes the period-two chatter
of a fixed-step descent sliding along an obstacle; on the paper scene it changes max psi by
< 0.05 deg and shortens P_long by 0.23 against the raw walk); the end points and escape
vertices are kept.

On the paper scene (measured, not tuned): with these gains the classic APF does *not* lock
as the paper's APF1 does (Table 4: 0.17 from an obstacle, P_long 16.71). In 3D a point
robot slides around the non-symmetric obstacles of that scene; APF1 reaches the goal and
fails only the deflection limit. It does not lock for any k_rep in [0.1, 30] with d0 in
{1, 1.5, 2}; for d0 = 3 (the goal, 2.08 from Obs2, is then repelled) it locks 0.1-0.4 from
the goal, the goal-unreachable case that APF2's distance correction removes. Symmetric or
concave traps (a plate or a cup across the axis) lock it as expected (test_apf.py).
"""

import dataclasses
import math
import time
from typing import Callable, List, Optional, Tuple

from mpemda_ros import selection
from mpemda_ros.evaluation import first_step_in_range
from mpemda_ros.problem import (
    assemble_path, CancelCallback, PlanningProblem, PlanResult, PlanStatus)
import numpy as np

#: The 6 central-difference offsets (unit), shape (6, 3).
_FD_DIRECTIONS = np.vstack([np.eye(3), -np.eye(3)])


@dataclasses.dataclass(frozen=True)
class ApfParams:
    """
    Parameters of the APF baselines (defaults: the textbook values of the module doc).

    Attributes
    ----------
    k_att : float
        Attractive gain.
    k_rep : float or None
        Repulsive gain; None applies the balance rule k_att |knee - g| c^2 / (1/c - 1/d0).
    influence : float
        d0, the distance beyond which an obstacle does not repel.
    step : float
        Fixed step length of the descent (APF1-3).
    max_steps : int
        Step cap of one descent (APF1-3, over all escapes together).
    stall_window : int
        Steps over which progress is measured.
    stall_ratio : float
        A stall: net displacement over the window below this fraction of its length.
    fd_step : float
        Offset h of the central differences.
    collision_distance : float
        A point with d_obs at or below this lies in an obstacle.
    n_f : float
        Exponent of the distance correction of APF2 (Fan et al. [17]).
    hexagon_radius : float
        First probe radius of the hexagon escape of APF2 (doubled up to ``escape_levels``
        times).
    escape_levels : int
        Number of probe radii of APF2 (r, 2r, 4r, ...).
    max_escapes : int
        Escapes of APF2/APF3 before they give up with LOCAL_MINIMUM.
    fill_amplitude : float
        Height of the filling bump of APF3 (relative to the potential depth, see
        :func:`plan_apf3`); doubled each time the same minimum is met again.
    fill_width : float
        Standard deviation sigma of the Gaussian filling bump (d0 / 2: the scale of the
        obstacles' influence).
    backtrack_steps : int
        Steps that APF3 backtracks after filling (d0 / step: one influence distance).
    rrt_iterations : int
        Iteration bound of APF4.
    rrt_step : float
        Extension length of APF4.
    goal_bias : float
        Probability that APF4 samples the goal.
    apf_weight : float
        Weight of the unit APF force in APF4's steering direction.
    seed : int
        Seed of APF4's ``np.random.default_rng``.
    shortcut : bool
        Shortcut APF4's tree path.
    sample_margin : float
        APF4 samples the box around knee and goal grown by this margin (cut by the walls).
    output_spacing : float
        Minimum vertex spacing of the returned descent paths.

    """

    k_att: float = 1.0
    k_rep: Optional[float] = None
    influence: float = 2.5
    step: float = 0.05
    max_steps: int = 4000
    stall_window: int = 40
    stall_ratio: float = 0.2
    fd_step: float = 1e-5
    collision_distance: float = 1e-6
    n_f: float = 2.0
    hexagon_radius: float = 0.5
    escape_levels: int = 4
    max_escapes: int = 30
    fill_amplitude: float = 1.0
    fill_width: float = 1.0
    backtrack_steps: int = 40
    rrt_iterations: int = 3000
    rrt_step: float = 0.5
    goal_bias: float = 0.1
    apf_weight: float = 1.0
    seed: int = 0
    shortcut: bool = True
    sample_margin: float = 4.0
    output_spacing: float = 0.1


DEFAULT_PARAMS = ApfParams()


def distance_gradient(scene, points: np.ndarray, h: float = 1e-5
                      ) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return d_obs and its gradient by central finite differences, in one distance call.

    grad d(p) ~ [d(p + h e_i) - d(p - h e_i)] / (2 h), i = x, y, z. ``scene.distance`` is
    1-Lipschitz and exact, so the error is O(h^2) where d is smooth (the error bound is
    h^2 |d'''| / 6) and the gradient is a unit vector outside obstacles; inside (d = 0) it
    is zero.

    Parameters
    ----------
    scene : Scene
        Provides ``distance(points (M, 3)) -> (M,)``.
    points : ndarray, shape (M, 3)
        Query points.
    h : float
        Difference offset.

    Returns
    -------
    d : ndarray, shape (M,)
        d_obs at the points.
    grad : ndarray, shape (M, 3)
        Its gradient.

    """
    p = np.asarray(points, float).reshape(-1, 3)
    m = len(p)
    probes = np.concatenate([p, (p[:, None, :] + h * _FD_DIRECTIONS[None]).reshape(-1, 3)])
    values = np.asarray(scene.distance(probes), float)
    d = values[:m]
    offsets = values[m:].reshape(m, 6)
    with np.errstate(invalid='ignore'):
        grad = (offsets[:, :3] - offsets[:, 3:]) / (2.0 * h)
    # Far from everything (an empty scene: d = inf) the gradient is taken as zero.
    grad[~np.isfinite(grad)] = 0.0
    return d, grad


def segments_clear(scene, origin: np.ndarray, ends: np.ndarray, clearance: float,
                   spacing: float = 0.05) -> np.ndarray:
    """
    Return which segments origin -> ends[s] keep d_obs > clearance (one distance call).

    Samples every segment at a spacing of at most ``spacing``; a segment passes when every
    sample has d_obs > clearance + spacing / 2, which by the 1-Lipschitz property of d_obs
    guarantees d_obs > clearance along the whole segment.

    Parameters
    ----------
    scene : Scene
        Provides ``distance``.
    origin : ndarray, shape (3,) or (S, 3)
        Segment start(s).
    ends : ndarray, shape (S, 3)
        Segment ends.
    clearance : float
        Required distance.
    spacing : float
        Sample spacing.

    Returns
    -------
    ndarray of bool, shape (S,)

    """
    ends = np.asarray(ends, float).reshape(-1, 3)
    origin = np.broadcast_to(np.asarray(origin, float), ends.shape)
    if len(ends) == 0:
        return np.zeros(0, bool)
    length = float(np.max(np.linalg.norm(ends - origin, axis=1)))
    count = max(2, int(math.ceil(length / spacing)) + 1)
    t = np.linspace(0.0, 1.0, count)[None, :, None]
    samples = origin[:, None, :] + t * (ends - origin)[:, None, :]
    d = np.asarray(scene.distance(samples.reshape(-1, 3)), float).reshape(len(ends), count)
    return np.all(d > clearance + 0.5 * spacing, axis=1)


class ApfField:
    """
    Attractive/repulsive potential and force, optionally distance-corrected and filled.

    ``U = 1/2 k_att rho^2 + 1/2 k_rep (1/d - 1/d0)^2 c(rho) + sum_j A_j exp(-|p - m_j|^2 /
    (2 sigma^2))`` with rho = |p - g|, c = 1 (classic, Khatib) or c = (rho / rho_0)^n_f
    (Fan et al. [17]; rho_0 = |knee - g| normalises the factor to 1 at the start, which
    only rescales k_rep). The force is -grad U; with the correction it has the two
    components of [17]::

        F_rep1 = k_rep (1/d - 1/d0) / d^2 c(rho) grad d             (away from the obstacle)
        F_rep2 = -n_f / 2 k_rep (1/d - 1/d0)^2 c(rho) / rho (p - g) / rho   (toward the goal)
    """

    def __init__(self, scene, goal: np.ndarray, k_att: float, k_rep: float, influence: float,
                 n_f: float = 0.0, rho0: float = 1.0, fd_step: float = 1e-5) -> None:
        self.scene = scene
        self.goal = np.asarray(goal, float)
        self.k_att = float(k_att)
        self.k_rep = float(k_rep)
        self.influence = float(influence)
        self.n_f = float(n_f)
        self.rho0 = float(rho0)
        self.fd_step = float(fd_step)
        self.bump_centres = np.zeros((0, 3))
        self.bump_amplitudes = np.zeros(0)
        self.bump_widths = np.zeros(0)

    def add_bump(self, centre: np.ndarray, amplitude: float, width: float) -> None:
        """Add a Gaussian filling bump A exp(-|p - centre|^2 / (2 width^2)) to U."""
        self.bump_centres = np.vstack([self.bump_centres, np.asarray(centre, float)[None]])
        self.bump_amplitudes = np.append(self.bump_amplitudes, float(amplitude))
        self.bump_widths = np.append(self.bump_widths, float(width))

    def _correction(self, rho: np.ndarray) -> np.ndarray:
        if self.n_f == 0.0:
            return np.ones_like(rho)
        return (rho / self.rho0) ** self.n_f

    def _bump_terms(self, p: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return the filling potential (M,) and its force (M, 3) at points (M, 3)."""
        if len(self.bump_amplitudes) == 0:
            return np.zeros(len(p)), np.zeros_like(p)
        delta = p[:, None, :] - self.bump_centres[None]                  # (M, B, 3)
        w2 = self.bump_widths ** 2
        g = self.bump_amplitudes * np.exp(-np.einsum('mbi,mbi->mb', delta, delta) / (2.0 * w2))
        return g.sum(axis=1), np.einsum('mb,mbi->mi', g / w2, delta)

    def potential(self, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return (U (M,), d_obs (M,)) at points of shape (M, 3); U = inf inside obstacles."""
        p = np.asarray(points, float).reshape(-1, 3)
        d = np.asarray(self.scene.distance(p), float)
        rho = np.linalg.norm(p - self.goal, axis=1)
        energy = 0.5 * self.k_att * rho ** 2
        with np.errstate(divide='ignore'):
            inv = np.where(d > 0.0, 1.0 / np.maximum(d, 1e-300), np.inf)
        rep = np.where(d < self.influence, 0.5 * self.k_rep * (inv - 1.0 / self.influence) ** 2,
                       0.0)
        energy = energy + rep * self._correction(rho) + self._bump_terms(p)[0]
        return energy, d

    def force(self, point: np.ndarray) -> Tuple[np.ndarray, float]:
        """Return (F = -grad U (3,), d_obs) at one point of shape (3,)."""
        p = np.asarray(point, float).reshape(1, 3)
        d, grad = distance_gradient(self.scene, p, self.fd_step)
        d = float(d[0])
        delta = p[0] - self.goal
        rho = float(np.linalg.norm(delta))
        force = -self.k_att * delta
        if 0.0 < d < self.influence:
            excess = 1.0 / d - 1.0 / self.influence
            corr = float(self._correction(np.array([rho]))[0])
            force = force + self.k_rep * excess / d ** 2 * corr * grad[0]
            if self.n_f != 0.0 and rho > 0.0:
                force = force - 0.5 * self.n_f * self.k_rep * excess ** 2 * corr / rho * \
                    delta / rho
        if len(self.bump_amplitudes):
            force = force + self._bump_terms(p)[1][0]
        return force, d


def _classic_gains(problem: PlanningProblem, params: ApfParams) -> Tuple[float, float]:
    """Return (k_att, k_rep) by the balance rule of the module docstring."""
    if params.k_rep is not None:
        return params.k_att, float(params.k_rep)
    c = max(problem.config.robot.clearance, 1e-3)
    c = min(c, 0.9 * params.influence)
    rho0 = float(np.linalg.norm(np.asarray(problem.goal, float) - problem.junction))
    return params.k_att, params.k_att * rho0 * c * c / (1.0 / c - 1.0 / params.influence)


class _JunctionCone:
    """
    The selection range of the junction of a committed prefix: psi_max about its direction.

    The widest first-point range (n = 1, :func:`mpemda_ros.selection.first_point_angle`).
    """

    def __init__(self, problem: PlanningProblem) -> None:
        self.origin = problem.junction
        self.axis = problem.junction_direction
        self.half = float(selection.first_point_angle(
            1.0, math.radians(problem.config.robot.psi_max_deg)))
        self.cos_half = math.cos(self.half)

    def clip(self, direction: np.ndarray) -> np.ndarray:
        """Return the unit ``direction`` turned onto the cone's rim if it lies outside."""
        cosine = float(direction @ self.axis)
        if cosine >= self.cos_half:
            return direction
        normal = direction - cosine * self.axis
        size = float(np.linalg.norm(normal))
        if size < 1e-12:
            normal = selection.frame_from_axis(self.axis)[:, 0]
        else:
            normal = normal / size
        return math.cos(self.half) * self.axis + math.sin(self.half) * normal

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Return which points (M, 3) lie in the cone from the junction, (M,) bool."""
        delta = np.asarray(points, float).reshape(-1, 3) - self.origin
        length = np.linalg.norm(delta, axis=1)
        return (length < 1e-12) | (delta @ self.axis >= (self.cos_half - 1e-9) *
                                   np.maximum(length, 1e-12))


def _junction_cone(problem: PlanningProblem) -> Optional[_JunctionCone]:
    """Return the junction's cone of a problem with a committed prefix, else None."""
    return None if problem.committed is None else _JunctionCone(problem)


class _Outcome:
    """How one descent ended."""

    __slots__ = ('kind', 'index', 'point', 'reason')

    def __init__(self, kind: str, index: int = -1, point: Optional[np.ndarray] = None,
                 reason: str = '') -> None:
        self.kind = kind        # goal, stall, orbit, collision, cancel, cap
        self.index = index      # for a stall: index of the lock point in the points list
        self.point = point
        self.reason = reason


class _Descent:
    """Fixed-step descent along F / |F| with stall, revisit and orbit detection."""

    def __init__(self, problem: PlanningProblem, field: ApfField, params: ApfParams,
                 cancel: Optional[CancelCallback]) -> None:
        self.problem = problem
        self.field = field
        self.params = params
        self.cancel = cancel
        self.goal = np.asarray(problem.goal, float)
        self.points: List[np.ndarray] = [problem.junction.copy()]
        self.steps = 0
        self.keep: List[int] = [0]   # indices that thinning must keep
        # With a committed prefix: the steps within output_spacing of the junction stay in
        # its cone, so the thinned path's first vertex lies in it (a cone is convex).
        self.cone = _junction_cone(problem)

    def run(self, start_index: int) -> _Outcome:
        """Descend from ``points[-1]``; stall detection only looks at points >= start_index."""
        prm = self.params
        step = prm.step
        window = prm.stall_window
        # The walk since start_index, in a preallocated array for the revisit test.
        history = np.empty((len(self.points) - start_index + prm.max_steps + 2, 3))
        count = len(self.points) - start_index
        history[:count] = np.asarray(self.points[start_index:], float)
        while True:
            if self.cancel is not None and self.cancel():
                return _Outcome('cancel', reason='cancelled by the caller')
            point = self.points[-1]
            if np.linalg.norm(point - self.goal) <= step + 1e-12:
                self.points.append(self.goal.copy())
                return _Outcome('goal')
            if self.steps >= prm.max_steps:
                return self._stall(start_index, 'step cap of %d reached' % prm.max_steps,
                                   kind='cap')
            force, d = self.field.force(point)
            if d <= prm.collision_distance:
                return _Outcome('collision', reason='the walk entered an obstacle at %s' %
                                _fmt(point))
            norm = float(np.linalg.norm(force))
            if not math.isfinite(norm) or norm < 1e-12:
                return self._stall(start_index, 'zero force (an exact equilibrium)')
            if self.cone is not None and \
                    np.linalg.norm(point - self.cone.origin) < prm.output_spacing:
                nxt = point + step * self.cone.clip(force / norm)
            else:
                nxt = point + step * force / norm
            self.points.append(nxt)
            self.steps += 1
            history[count] = nxt
            count += 1
            if count > 3:
                gaps = np.linalg.norm(history[:count - 2] - nxt, axis=1)
                if np.min(gaps) < 0.5 * step:
                    return self._stall(start_index, 'revisiting a point of the walk')
            if count > window:
                net = np.linalg.norm(nxt - history[count - 1 - window])
                if net < prm.stall_ratio * window * step:
                    return self._stall(start_index, 'net displacement %.3f over the last %d '
                                       'steps' % (net, window))

    def _stall(self, start_index: int, why: str, kind: str = 'stall') -> _Outcome:
        """Locate the lock point (lowest U of the recent window) and describe it."""
        prm = self.params
        recent_from = max(start_index, len(self.points) - prm.stall_window - 1)
        recent = np.asarray(self.points[recent_from:])
        energy, d = self.field.potential(recent)
        best = int(np.argmin(energy))
        lock = recent[best]
        # Cut the oscillation: the lock point is reached first where the walk first came
        # within one step of it.
        near = np.nonzero(np.linalg.norm(np.asarray(self.points[start_index:]) - lock, axis=1)
                          <= prm.step)[0]
        index = start_index + int(near[0]) if len(near) else recent_from + best
        del self.points[index + 1:]
        self.points[index] = lock
        goal_distance = float(np.linalg.norm(lock - self.goal))
        d_lock = float(d[best])
        if kind == 'stall' and _winding(recent, self.goal) >= 2.0 * math.pi:
            return _Outcome('orbit', index, lock, 'circling the goal at %.2f from it (%s)' % (
                goal_distance, why))
        reason = 'locked at %s, %.2f from the goal and %.2f from the nearest obstacle (%s)' \
            % (_fmt(lock), goal_distance, d_lock, why)
        return _Outcome(kind, index, lock, reason)


def _winding(points: np.ndarray, goal: np.ndarray) -> float:
    """Return the total angle swept around the goal by a polyline (K, 3), radians."""
    if len(points) < 3:
        return 0.0
    rel = points - goal
    a, b = rel[:-1], rel[1:]
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    dot = np.einsum('ij,ij->i', a, b)
    return float(np.sum(np.arctan2(cross, dot)))


def _fmt(point: np.ndarray) -> str:
    return '(%.2f, %.2f, %.2f)' % tuple(float(v) for v in point)


def _thin(points: List[np.ndarray], keep: List[int], spacing: float) -> np.ndarray:
    """
    Return the points (K, 3) with consecutive vertices at least ``spacing`` apart.

    The first and last points and the indices in ``keep`` are always kept.
    """
    pts = np.asarray(points, float)
    if len(pts) <= 2 or spacing <= 0.0:
        return pts
    must = {int(i) for i in keep if 0 <= i < len(pts)}
    must.update((0, len(pts) - 1))
    chosen = [0]
    for i in range(1, len(pts)):
        if i in must or np.linalg.norm(pts[i] - pts[chosen[-1]]) >= spacing:
            chosen.append(i)
    if len(chosen) >= 3 and np.linalg.norm(pts[chosen[-1]] - pts[chosen[-2]]) < \
            0.5 * spacing and chosen[-2] not in must:
        del chosen[-2]
    return pts[chosen]


def _result(problem: PlanningProblem, variant: str, status: PlanStatus, reason: str,
            points: np.ndarray, steps: int, started: float, info: dict) -> PlanResult:
    path = assemble_path(problem, np.asarray(points, float), True)
    if problem.committed is not None and status is PlanStatus.SUCCEEDED and \
            not first_step_in_range(problem, path):
        status = PlanStatus.LIMIT_VIOLATED
        reason = 'the junction with the committed prefix leaves the selection range'
    info = dict(info, discrete_points=len(points),
                planner_ms=(time.perf_counter() - started) * 1e3)
    return PlanResult(status=status, reason=reason, variant=variant, n=None, path=path,
                      steps=steps, info=info)


_KIND_STATUS = {
    'goal': PlanStatus.SUCCEEDED, 'stall': PlanStatus.LOCAL_MINIMUM,
    'cap': PlanStatus.LOCAL_MINIMUM, 'orbit': PlanStatus.ORBITING,
    'collision': PlanStatus.COLLISION, 'cancel': PlanStatus.CANCELLED,
}


def _finish_descent(problem: PlanningProblem, variant: str, descent: _Descent,
                    outcome: _Outcome, started: float, info: dict) -> PlanResult:
    status = _KIND_STATUS[outcome.kind]
    if outcome.point is not None:
        info = dict(info, lock_point=[float(v) for v in outcome.point],
                    lock_goal_distance=float(np.linalg.norm(outcome.point - descent.goal)),
                    lock_obstacle_distance=float(
                        problem.scene.distance(outcome.point[None, :])[0]))
    points = _thin(descent.points, descent.keep, descent.params.output_spacing)
    return _result(problem, variant, status, outcome.reason, points, descent.steps, started,
                   info)


def plan_apf1(problem: PlanningProblem, cancel: Optional[CancelCallback] = None,
              params: ApfParams = DEFAULT_PARAMS) -> PlanResult:
    """
    Plan with the classic APF (Khatib 1986): fixed-step descent of the classic field.

    F = -k_att (p - g) + k_rep (1/d - 1/d0) (1/d^2) grad d for d < d0 (module docstring),
    p_{k+1} = p_k + s F / |F|. No escape: a stall ends the plan with LOCAL_MINIMUM (the
    lock-up that the paper reports for APF1 in Table 4).

    Parameters
    ----------
    problem : PlanningProblem
        A validated problem (knee -> goal).
    cancel : callable, optional
        Checked at every step.
    params : ApfParams
        Gains and limits.

    Returns
    -------
    PlanResult
        Raw result (no metrics); ``info`` holds the gains and, on a stall, ``lock_point``,
        ``lock_goal_distance`` and ``lock_obstacle_distance``.

    """
    started = time.perf_counter()
    k_att, k_rep = _classic_gains(problem, params)
    field = ApfField(problem.scene, problem.goal, k_att, k_rep, params.influence,
                     fd_step=params.fd_step)
    descent = _Descent(problem, field, params, cancel)
    outcome = descent.run(0)
    info = {'k_att': k_att, 'k_rep': k_rep, 'influence': params.influence, 'escapes': 0}
    return _finish_descent(problem, 'APF1', descent, outcome, started, info)


def _hexagon_probes(axis: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """
    Return probe offsets (len(radii), 18, 3): regular hexagons about ``axis``.

    Three rings of 6 directions 60 deg apart: in the plane normal to the unit ``axis``
    (Fan et al.'s hexagon [17], lifted to 3D) and tilted 45 deg toward and away from it,
    the two rings staggered by 30 deg.
    """
    axis = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    dirs = []
    for tilt, phase in ((0.0, 0.0), (math.pi / 4, math.pi / 6), (-math.pi / 4, math.pi / 6)):
        angles = phase + np.arange(6) * math.pi / 3
        ring = math.cos(tilt) * (np.cos(angles)[:, None] * e1 + np.sin(angles)[:, None] * e2)
        dirs.append(ring + math.sin(tilt) * axis)
    dirs = np.vstack(dirs)
    return np.asarray(radii, float)[:, None, None] * dirs[None]


def plan_apf2(problem: PlanningProblem, cancel: Optional[CancelCallback] = None,
              params: ApfParams = DEFAULT_PARAMS) -> PlanResult:
    """
    Plan with the improved APF of Fan et al. [17]: distance-corrected repulsion + hexagon.

    Field: the classic one with the repulsive potential multiplied by (rho_g / rho_0)^n_f,
    rho_g = |p - g| (the distance correction factor of [17], after Ge and Cui's GNRON
    remedy), so that the repulsion vanishes at the goal and the goal stays reachable next
    to an obstacle; the force gains the component F_rep2 toward the goal
    (:class:`ApfField`). Escape (the regular-hexagon-guided method of [17], lifted to 3D):
    at a stall point p*, virtual points are placed on regular hexagons about the
    attraction direction (g - p*) at radii r, 2r, 4r, ... (:func:`_hexagon_probes`, all
    evaluated in one call); of those whose segment from p* keeps a safe distance
    (min(c, d(p*)) / 2), the walk moves to the lowest-potential one on the smallest radius
    that offers a potential below U(p*), else to the lowest-potential one of all, and
    continues. A minimum met again (within 2 r of an earlier one) starts the probes one
    radius further out.

    Parameters
    ----------
    problem : PlanningProblem
        A validated problem.
    cancel : callable, optional
        Checked at every step.
    params : ApfParams
        Gains and limits (``n_f``, ``hexagon_radius``, ``escape_levels``, ``max_escapes``).

    Returns
    -------
    PlanResult
        Raw result; ``info['escapes']`` counts the hexagon escapes,
        ``info['minima']`` lists where they started.

    """
    started = time.perf_counter()
    k_att, k_rep = _classic_gains(problem, params)
    rho0 = float(np.linalg.norm(np.asarray(problem.goal, float) - problem.junction))
    field = ApfField(problem.scene, problem.goal, k_att, k_rep, params.influence,
                     n_f=params.n_f, rho0=rho0, fd_step=params.fd_step)
    descent = _Descent(problem, field, params, cancel)
    minima: List[np.ndarray] = []
    info = {'k_att': k_att, 'k_rep': k_rep, 'influence': params.influence, 'n_f': params.n_f}
    start_index = 0
    while True:
        outcome = descent.run(start_index)
        if outcome.kind not in ('stall', 'orbit'):
            break
        lock = outcome.point
        if len(minima) >= params.max_escapes:
            outcome.reason = 'no escape after %d hexagon escapes; %s' % (
                len(minima), outcome.reason)
            break
        level = sum(1 for m in minima if np.linalg.norm(m - lock) < 2 * params.hexagon_radius)
        minima.append(lock.copy())
        target = _hexagon_escape(problem, field, lock, level, params)
        if target is None:
            outcome.reason = 'no free hexagon point around the stall; %s' % outcome.reason
            break
        descent.keep.extend([len(descent.points) - 1, len(descent.points)])
        descent.points.append(target)
        descent.steps += 1
        start_index = len(descent.points) - 1
    info.update(escapes=len(minima), minima=[[float(v) for v in m] for m in minima])
    return _finish_descent(problem, 'APF2', descent, outcome, started, info)


def _hexagon_escape(problem: PlanningProblem, field: ApfField, lock: np.ndarray, level: int,
                    params: ApfParams) -> Optional[np.ndarray]:
    """Return the virtual point that the hexagon escape moves to, or None."""
    axis = field.goal - lock
    if np.linalg.norm(axis) < 1e-9:
        axis = np.array([1.0, 0.0, 0.0])
    levels = params.escape_levels + level
    radii = params.hexagon_radius * 2.0 ** np.arange(level, levels)
    probes = lock + _hexagon_probes(axis, radii)              # (R, 18, 3)
    flat = probes.reshape(-1, 3)
    energy, d = field.potential(flat)
    d_lock = float(problem.scene.distance(lock[None, :])[0])
    safe = 0.5 * min(problem.config.robot.clearance, d_lock)
    ok = (d > safe) & segments_clear(problem.scene, lock, flat, safe)
    if not np.any(ok):
        return None
    u_lock = float(field.potential(lock[None, :])[0][0])
    energy = np.where(ok, energy, np.inf).reshape(len(radii), -1)
    lower = np.any(energy < u_lock, axis=1)
    if np.any(lower):
        ring = int(np.argmax(lower))
        return probes[ring, int(np.argmin(energy[ring]))].copy()
    flat_best = int(np.argmin(energy))
    return flat[flat_best].copy()


def plan_apf3(problem: PlanningProblem, cancel: Optional[CancelCallback] = None,
              params: ApfParams = DEFAULT_PARAMS) -> PlanResult:
    """
    Plan with the classic APF and the backtracking-filling escape of Wu et al. [15].

    At a stall point p* the minimum is filled: a Gaussian bump A exp(-|p - p*|^2 /
    (2 sigma^2)) is added to U (memory of the filled minima; a minimum met again within
    sigma of a filled one doubles that bump instead). The first amplitude is
    ``fill_amplitude`` times the potential depth, U(p_b) - U(p*), between the point
    ``backtrack_steps`` back on the walk and p*, so that the fill is of the size of the
    basin. The walk then backtracks to p_b, the dead end is cut from the path, and the
    descent continues on the filled field. Because a fill centred on a minimum of a
    mirror-symmetric scene keeps the descent on the mirror plane, the restart point is
    offset from p_b by one step along a direction normal to the attraction that turns by
    the golden angle at every escape (a deterministic symmetry breaking; negligible in
    generic scenes).

    Parameters
    ----------
    problem : PlanningProblem
        A validated problem.
    cancel : callable, optional
        Checked at every step.
    params : ApfParams
        Gains and limits (``fill_amplitude``, ``fill_width``, ``backtrack_steps``,
        ``max_escapes``).

    Returns
    -------
    PlanResult
        Raw result; ``info['fills']`` lists the filled minima and their amplitudes.

    """
    started = time.perf_counter()
    k_att, k_rep = _classic_gains(problem, params)
    field = ApfField(problem.scene, problem.goal, k_att, k_rep, params.influence,
                     fd_step=params.fd_step)
    descent = _Descent(problem, field, params, cancel)
    info = {'k_att': k_att, 'k_rep': k_rep, 'influence': params.influence}
    start_index = 0
    escapes = 0
    golden = math.pi * (3.0 - math.sqrt(5.0))
    while True:
        outcome = descent.run(start_index)
        if outcome.kind not in ('stall', 'orbit'):
            break
        if escapes >= params.max_escapes:
            outcome.reason = 'no escape after %d fills; %s' % (escapes, outcome.reason)
            break
        lock = outcome.point
        back = max(0, outcome.index - params.backtrack_steps)
        p_back = np.asarray(descent.points[back], float)
        gaps = np.linalg.norm(field.bump_centres - lock, axis=1)
        if len(gaps) and np.min(gaps) < params.fill_width:
            field.bump_amplitudes[int(np.argmin(gaps))] *= 2.0
        else:
            energy = field.potential(np.vstack([p_back, lock]))[0]
            depth = max(float(energy[0] - energy[1]), 1e-3)
            field.add_bump(lock, params.fill_amplitude * depth, params.fill_width)
        # Backtrack: cut the dead end and restart next to p_back.
        del descent.points[back + 1:]
        descent.keep = [k for k in descent.keep if k <= back]
        axis = field.goal - p_back
        axis = axis / max(np.linalg.norm(axis), 1e-12)
        offset = _hexagon_probes(axis, np.array([params.step]))[0, 0]
        angle = golden * escapes
        offset = _rotate(offset, axis, angle)
        restart = p_back + offset
        if problem.scene.distance(restart[None, :])[0] > params.collision_distance:
            descent.points.append(restart)
        descent.keep.append(len(descent.points) - 1)
        descent.steps += 1
        escapes += 1
        start_index = len(descent.points) - 1
    info.update(escapes=escapes, fills=[
        {'centre': [float(v) for v in c], 'amplitude': float(a)}
        for c, a in zip(field.bump_centres, field.bump_amplitudes)])
    return _finish_descent(problem, 'APF3', descent, outcome, started, info)


def _rotate(vector: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotate a vector (3,) about a unit axis (3,) by ``angle`` (Rodrigues)."""
    c, s = math.cos(angle), math.sin(angle)
    return vector * c + np.cross(axis, vector) * s + axis * np.dot(axis, vector) * (1.0 - c)


def _sample_box(problem: PlanningProblem, margin: float) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return (low (3,), high (3,)): the junction-goal box grown by ``margin``, cut by the walls.

    The junction is the knee without a committed prefix.
    """
    pts = np.vstack([problem.junction, np.asarray(problem.goal, float)])
    low = pts.min(axis=0) - margin
    high = pts.max(axis=0) + margin
    for wall in getattr(problem.scene, 'walls', ()):
        point = np.asarray(getattr(wall, 'point', np.zeros(3)), float)
        normal = np.asarray(getattr(wall, 'normal', np.zeros(3)), float)
        norm = np.linalg.norm(normal)
        if norm < 1e-12:
            continue
        normal = normal / norm
        axis = int(np.argmax(np.abs(normal)))
        if abs(abs(normal[axis]) - 1.0) > 1e-9:
            continue
        if normal[axis] > 0:      # free side is coordinate >= point
            low[axis] = max(low[axis], point[axis])
        else:
            high[axis] = min(high[axis], point[axis])
    high = np.maximum(high, low)
    return low, high


def plan_apf4(problem: PlanningProblem, cancel: Optional[CancelCallback] = None,
              params: ApfParams = DEFAULT_PARAMS) -> PlanResult:
    """
    Plan with an APF-guided random tree as in Wang et al. [18] / Wu et al. [19].

    Each iteration samples q_rand (the goal with probability ``goal_bias``, else uniform
    in the knee-goal box grown by ``sample_margin`` and cut by the walls), takes the
    nearest tree node q_near (one vectorized distance over the tree) and extends it by
    ``rrt_step`` along u = unit(unit(q_rand - q_near) + w unit(F(q_near))), F the classic
    APF force (the potential-guided extension of [18]/[19]). The new edge is kept when its
    segment keeps d_obs > c (the planners' clearance; :func:`segments_clear`). The search
    ends when the goal is within one extension and visible with clearance (SUCCEEDED),
    after ``rrt_iterations`` iterations (NO_PATH), or on cancel. The tree path is then
    shortcut greedily (from each vertex to the farthest later one visible with clearance).
    The RNG is ``np.random.default_rng(seed)``: the same problem and seed give the same
    path.

    Parameters
    ----------
    problem : PlanningProblem
        A validated problem.
    cancel : callable, optional
        Checked at every iteration.
    params : ApfParams
        ``rrt_iterations``, ``rrt_step``, ``goal_bias``, ``apf_weight``, ``seed``,
        ``shortcut``, ``sample_margin`` and the classic gains.

    Returns
    -------
    PlanResult
        Raw result; ``info`` holds the tree size, iterations and the path length before and
        after shortcutting.

    """
    started = time.perf_counter()
    rng = np.random.default_rng(params.seed)
    k_att, k_rep = _classic_gains(problem, params)
    field = ApfField(problem.scene, problem.goal, k_att, k_rep, params.influence,
                     fd_step=params.fd_step)
    scene = problem.scene
    clearance = problem.config.robot.clearance
    goal = np.asarray(problem.goal, float)
    knee = problem.junction
    cone = _junction_cone(problem)
    low, high = _sample_box(problem, params.sample_margin)
    capacity = params.rrt_iterations + 2
    nodes = np.empty((capacity, 3))
    parent = np.full(capacity, -1, dtype=int)
    nodes[0] = knee
    count = 1
    info = {'k_att': k_att, 'k_rep': k_rep, 'seed': params.seed}
    status, reason = PlanStatus.NO_PATH, ''
    goal_index = -1
    iterations = 0
    if segments_clear(scene, knee, goal[None, :], clearance)[0] and \
            (cone is None or cone.contains(goal[None, :])[0]):
        nodes[1], parent[1], count, goal_index = goal, 0, 2, 1
    for iterations in range(1, params.rrt_iterations + 1):
        if cancel is not None and cancel():
            status, reason = PlanStatus.CANCELLED, 'cancelled by the caller'
            iterations -= 1
            break
        if goal_index >= 0:
            iterations -= 1
            break
        if rng.random() < params.goal_bias:
            sample = goal
        else:
            sample = low + rng.random(3) * (high - low)
        gaps = np.linalg.norm(nodes[:count] - sample, axis=1)
        near = int(np.argmin(gaps))
        q_near = nodes[near]
        if gaps[near] < 1e-9:
            continue
        direction = (sample - q_near) / gaps[near]
        force, _ = field.force(q_near)
        norm = float(np.linalg.norm(force))
        if norm > 1e-12 and math.isfinite(norm):
            direction = direction + params.apf_weight * force / norm
        length = float(np.linalg.norm(direction))
        if length < 1e-9:
            continue
        if cone is not None and near == 0:
            # The root's edges start the planned part: in the junction's cone.
            direction, length = cone.clip(direction / length), 1.0
        q_new = q_near + min(params.rrt_step, gaps[near]) * direction / length
        if not segments_clear(scene, q_near, q_new[None, :], clearance)[0]:
            continue
        nodes[count], parent[count] = q_new, near
        count += 1
        if np.linalg.norm(goal - q_new) <= params.rrt_step and \
                segments_clear(scene, q_new, goal[None, :], clearance)[0]:
            nodes[count], parent[count] = goal, count - 1
            goal_index = count
            count += 1
    info.update(tree_size=count, iterations=iterations)
    if goal_index >= 0 and status is not PlanStatus.CANCELLED:
        chain = [goal_index]
        while parent[chain[-1]] >= 0:
            chain.append(int(parent[chain[-1]]))
        points = nodes[chain[::-1]]
        info['tree_path_length'] = _length(points)
        status, reason = PlanStatus.SUCCEEDED, ''
        if params.shortcut:
            points, cancelled = _shortcut(scene, points, clearance, cancel, cone)
            if cancelled:
                status, reason = PlanStatus.CANCELLED, 'cancelled by the caller (shortcut)'
        info['path_length'] = _length(points)
        steps = iterations
    else:
        if status is not PlanStatus.CANCELLED:
            gaps = np.linalg.norm(nodes[:count] - goal, axis=1)
            best = int(np.argmin(gaps))
            reason = 'no path after %d iterations (tree of %d nodes, nearest %.2f from the ' \
                'goal)' % (iterations, count, gaps[best])
            chain = [best]
            while parent[chain[-1]] >= 0:
                chain.append(int(parent[chain[-1]]))
            points = nodes[chain[::-1]]
        else:
            points = nodes[:1]
        steps = iterations
    return _result(problem, 'APF4', status, reason, points, steps, started, info)


def _length(points: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def _shortcut(scene, points: np.ndarray, clearance: float,
              cancel: Optional[Callable[[], bool]],
              cone: Optional[_JunctionCone] = None) -> Tuple[np.ndarray, bool]:
    """
    Greedy shortcut: from each kept vertex jump to the farthest visible later vertex.

    Returns the shortcut points (K', 3) and whether ``cancel`` stopped it (the rest of
    the tree path is then kept as it is). With a junction ``cone`` the jump from the first
    vertex (the junction) stays in it.
    """
    kept = [0]
    i = 0
    last = len(points) - 1
    cancelled = False
    while i < last:
        if cancel is not None and cancel():
            cancelled = True
            break
        later = np.arange(i + 1, last + 1)
        ok = segments_clear(scene, points[i], points[later], clearance)
        if cone is not None and i == 0:
            ok &= cone.contains(points[later])
        ok[0] = True      # the tree edge itself was checked
        j = int(later[np.nonzero(ok)[0][-1]])
        kept.append(j)
        i = j
    if kept[-1] != last:
        kept.extend(range(kept[-1] + 1, last + 1))
    return points[kept], cancelled
