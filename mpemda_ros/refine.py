"""
J-optimal refinement of a planned path (beyond the paper).

The greedy MPE-MDA step rule stops at a path whose score J of Eq. 8 is far from the best
that the scene allows (docs/paper_notes.md, point 10). :func:`refine_path` moves the path's
points to maximise J subject to the three constraints of Eq. 8, then verifies the result
with the same honest evaluation as the planners (:func:`mpemda_ros.evaluation.evaluate_path`)
and keeps the input when the result is not better.

Method
------
1. **Resample.** The planned part (from the anchor, the end of the path's straight run along
   +X, normally the knee ``start + straight_length e_x``, to the goal) is resampled to ``K``
   segments of equal arc length ``h ~ L / m`` (``m`` = :data:`STEPS_PER_LINK`). The anchor
   and the goal stay fixed; the ``K - 1`` interior vertices ``x_i`` move.
2. **Epigraph problem** (exact max and min, no softmax needed by SLSQP's active set)::

       maximise   log(psi_limit - t_psi) + 3 log(t_d - c) - 3 log(P0 + u - P_min)   (Eq. 8)
       subject to |x_{i+1} - x_i|^2 = (u / K)^2         (equal segments: P_long = P0 + u)
                  d_obs(p_k) >= t_d                     (dense samples p_k on every segment)
                  cos angle(q_b - q_a, q_c - q_b) >= cos t_psi   (every chord window)
                  P_min < P0 + u < P_max,  t_psi < psi_limit,  t_d > c

   over ``z = (x_1..x_{K-1}, u, t_psi, t_d)`` (u: length of the planned part) with
   :func:`scipy.optimize.minimize` (``method='SLSQP'``); ``P0`` is the fixed length of the
   straight feed before the anchor. The objective is scaled by :data:`OBJECTIVE_SCALE`:
   SLSQP starts from the identity Hessian, so the scale sets its first step (unscaled, the
   first step jumps to the length bound and the line search fails).
   * **max psi surrogate.** In the follow-the-leader motion every joint lies on the path and
     consecutive joints are a chord L apart, so psi is the angle between two successive
     chords of length ~L. With equal segments, the windows ``(q(s), q(s + m), q(s + 2m))``
     of points at fractional vertex indices ``s`` (vertices and segment midpoints) are such
     chord pairs; the straight run behind the anchor is prepended (along -X, spacing h), so
     that the first links (link 0 is +X) are covered too. The cosine form is smooth even
     at psi = 0.
   * **min d_obs.** ``scene.distance`` (exact) at :data:`SAMPLES_PER_SEGMENT` points per
     segment; its gradient by vectorised central differences (d is 1-Lipschitz and smooth
     away from the medial axes, where the minimum never sits).
   * The straight feed before the anchor is fixed: its clearance caps ``t_d``.
   * With a committed prefix (``problem.committed``) the anchor is the junction, the end
     of the prefix, and the whole prefix stays fixed (the arm is moving along it); the
     virtual points behind the anchor run along ``-problem.junction_direction``, and a
     result whose first planned segment leaves the junction's widest selection range
     (psi_max about that direction, :func:`mpemda_ros.evaluation.first_step_in_range`) is
     not accepted.
3. **Verify.** The optimum is evaluated with ``evaluate_path(problem, path, body=True)``:
   true max psi over the whole motion, min d_obs along every segment, whole-body clearance.
   It is accepted only when every constraint that the input met still holds, J does not
   decrease and the whole-body clearance stays above the limit (or, when the input's was not,
   does not decrease). Otherwise the step is halved toward the resampled input (a few
   times), and at the end the input is returned unchanged with the reason.

Inputs that fail a constraint of Eq. 8 (J = 0, no log) or that are degenerate are returned
unchanged with a reason; the function never raises. It is deterministic (no randomness;
SLSQP is deterministic) as long as the iteration cap or convergence ends the run: the
wall-time cap (a safety net, :data:`TIME_LIMIT_MS`) depends on the machine's load. It
honours a ``cancel`` callback (checked at every function evaluation).

Measured on the paper's scene (2 cores, loaded): ES3's best path (n = 1.2), J x 100
58.5 -> 845.6 (P_long 20.393, max psi 22.14 deg, min d_obs 0.893, whole-body clearance
0.736) in about 60-70 ms (36 SLSQP iterations, verification included).
"""

import contextlib
import dataclasses
import functools
import math
import threading
import time
from typing import Any, Callable, Iterator, List, Optional, Sequence, Tuple

from mpemda_ros.evaluation import evaluate_path, first_step_in_range, path_length
from mpemda_ros.problem import PathMetrics, PlanningProblem
import numpy as np
from threadpoolctl import ThreadpoolController

#: Segments per link length L of the resampled path (h ~ L / m).
STEPS_PER_LINK = 4
#: Distance samples per segment for the d_obs constraints.
SAMPLES_PER_SEGMENT = 6
#: Central-difference step of the distance gradient.
GRAD_STEP = 1e-5
#: Scale of the objective -log J: sets SLSQP's first steps (its initial Hessian is I).
OBJECTIVE_SCALE = 0.03
#: Default SLSQP iteration cap and wall-time cap (ms) of the optimisation.
MAX_ITER = 60
TIME_LIMIT_MS = 500.0
#: Back-off factors toward the resampled input when the optimum fails the verification.
BACKOFF = (0.5, 0.25)
_RAY_TOL = 1e-9
_MARGIN = 1e-6   # keeps the logs finite at the bounds


#: SLSQP stopping tolerance on the scaled objective (1e-6 / OBJECTIVE_SCALE in log J).
FTOL = 1e-6


@functools.lru_cache(maxsize=None)
def _blas_controller() -> ThreadpoolController:
    """Return the controller of the BLAS libraries loaded (once: scanning costs ~2 ms)."""
    return ThreadpoolController()


_blas_lock = threading.Lock()
_blas_users: List[Any] = [0, None]   # refinements running, the limiter they share


@contextlib.contextmanager
def _single_blas_thread() -> Iterator[None]:
    """
    Run the block with one BLAS thread (restored when the last such block ends).

    SLSQP works on small dense matrices: on a loaded 2-core machine OpenBLAS's worker
    threads make it several times slower (measured 500 ms against 80 ms for 40
    iterations). The limit (:mod:`threadpoolctl`) is process-wide, so concurrent
    refinements share one: the first sets it and the last restores the original limits
    (each restoring its own would leave the limit at 1 when they overlap).
    """
    with _blas_lock:
        if _blas_users[0] == 0:
            _blas_users[1] = _blas_controller().limit(limits=1, user_api='blas')
        _blas_users[0] += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_users[0] -= 1
            if _blas_users[0] == 0:
                _blas_users[1].restore_original_limits()
                _blas_users[1] = None


class _Stop(Exception):
    """Raised inside the SLSQP callbacks to stop early (cancel or time cap)."""

    def __init__(self, cancelled: bool) -> None:
        super().__init__('cancelled' if cancelled else 'time limit')
        self.cancelled = cancelled


@dataclasses.dataclass
class RefineResult:
    """
    Outcome of :func:`refine_path`.

    Attributes
    ----------
    path : ndarray, shape (K, 3)
        The refined path (the input, unchanged, when ``improved`` is False).
    metrics : PathMetrics or None
        Honest evaluation of ``path`` (``evaluate_path(..., body=True)``); None only when
        the input could not be evaluated.
    metrics_before : PathMetrics or None
        Honest evaluation of the input.
    improved : bool
        The returned path is the refined one.
    reason : str
        Why the input was kept, or how the refined path was found.
    iterations : int
        SLSQP iterations.
    refine_ms : float
        Wall time of the whole refinement, verification included.

    """

    path: np.ndarray
    metrics: Optional[PathMetrics]
    metrics_before: Optional[PathMetrics]
    improved: bool
    reason: str
    iterations: int = 0
    refine_ms: float = 0.0


def _anchor_index(path: np.ndarray, straight_length: float) -> int:
    """
    Return the index of the last leading vertex on the +X ray within the straight feed.

    The vertices before it (start, knee) stay fixed; the planned part begins there.
    """
    rel = path - path[0]
    index, run = 0, 0.0
    for i in range(1, len(path) - 1):
        on_ray = math.hypot(rel[i, 1], rel[i, 2]) <= _RAY_TOL and rel[i, 0] >= run - _RAY_TOL
        if not on_ray or rel[i, 0] > straight_length + _RAY_TOL:
            break
        index, run = i, float(rel[i, 0])
    return index


def _resample(points: np.ndarray, count: int) -> np.ndarray:
    """Return ``count + 1`` points at equal arc length along a polyline (M, 3) -> (count+1, 3)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])
    points = points[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-12])])
    s = np.linspace(0.0, cum[-1], count + 1)
    return np.stack([np.interp(s, cum, points[:, k]) for k in range(3)], axis=1)


def _blend(index: np.ndarray, size: int) -> np.ndarray:
    """Return the matrix (len(index), size) of linear interpolation at fractional indices."""
    lo = np.minimum(np.floor(index).astype(int), size - 2)
    frac = index - lo
    out = np.zeros((len(index), size))
    rows = np.arange(len(index))
    out[rows, lo] = 1.0 - frac
    out[rows, lo + 1] += frac
    return out


class _Surrogate:
    """
    Smooth constraint functions of the epigraph problem and their Jacobians.

    Full vertex array ``V`` (shape (n_full, 3)): ``2m`` virtual points behind the anchor
    along -X (spacing h), the anchor, the ``K - 1`` interior vertices, the goal.
    """

    def __init__(self, problem: PlanningProblem, anchor: np.ndarray, goal: np.ndarray,
                 count: int, prefix_length: float, prefix_min_d: float,
                 steps_per_link: int = STEPS_PER_LINK) -> None:
        cfg = problem.config
        self.scene = problem.scene
        self.anchor, self.goal, self.K = anchor, goal, count
        self.m = int(steps_per_link)
        self.n_virtual = 2 * self.m
        self.n_full = self.n_virtual + count + 1
        self.n_x = 3 * (count - 1)
        self.P0 = prefix_length
        self.P_min, self.P_max = problem.length_bounds
        self.psi_limit = math.radians(cfg.robot.psi_limit_deg)
        self.clearance = cfg.robot.clearance
        self.prefix_min_d = prefix_min_d
        # The virtual points behind the anchor: along -X, or back along the last committed
        # segment with a committed prefix (None: the x components, as for +X).
        self.back_axis = None if problem.committed is None else problem.junction_direction
        # Windows of three points at fractional vertex indices s, s + m, s + 2m (vertices
        # and segment midpoints); each point is a constant blend of two vertices (rows of
        # the blend matrices, shape (windows, n_full)).
        last = self.n_full - 1
        starts = np.arange(0.0, last - 2 * self.m + 1e-9, 0.5)
        self.win_blend = [_blend(starts + k * self.m, self.n_full) for k in range(3)]
        # Distance samples on the planned segments (anchor .. goal) plus the goal.
        t = np.arange(SAMPLES_PER_SEGMENT) / SAMPLES_PER_SEGMENT
        index = self.n_virtual + np.concatenate([np.repeat(np.arange(count), len(t)) +
                                                 np.tile(t, count), [count]])
        self.d_blend = _blend(index, self.n_full)
        seg_blend = np.zeros((count, self.n_full))
        rows = np.arange(count)
        seg_blend[rows, self.n_virtual + rows + 1] = 1.0
        seg_blend[rows, self.n_virtual + rows] = -1.0
        self.seg_blend = seg_blend
        self._offsets = GRAD_STEP * np.vstack([np.eye(3), -np.eye(3)])
        self._cache_z: Optional[np.ndarray] = None

    # -- variables -----------------------------------------------------------------------
    def pack(self, interior: np.ndarray, u: float, t_psi: float, t_d: float) -> np.ndarray:
        return np.concatenate([interior.ravel(), [u, t_psi, t_d]])

    def vertices(self, z: np.ndarray) -> np.ndarray:
        h = z[self.n_x] / self.K
        back = self.anchor - h * np.arange(self.n_virtual, 0, -1)[:, None] * (
            np.array([1.0, 0.0, 0.0]) if self.back_axis is None else self.back_axis)
        return np.vstack([back, self.anchor, z[:self.n_x].reshape(-1, 3), self.goal])

    def path(self, z: np.ndarray) -> np.ndarray:
        """Return the planned part (anchor .. goal), shape (K + 1, 3)."""
        return self.vertices(z)[self.n_virtual:]

    def _to_z(self, g_v: np.ndarray) -> np.ndarray:
        """Map a Jacobian wrt V (rows, n_full, 3) to one wrt z (rows, n_x + 3)."""
        rows = g_v.shape[0]
        out = np.zeros((rows, self.n_x + 3))
        out[:, :self.n_x] = g_v[:, self.n_virtual + 1:self.n_full - 1].reshape(rows, -1)
        k = np.arange(self.n_virtual, 0, -1)
        behind = g_v[:, :self.n_virtual, 0] if self.back_axis is None else \
            g_v[:, :self.n_virtual] @ self.back_axis
        out[:, self.n_x] = -(behind @ k) / self.K
        return out

    # -- objective (minimised: -s log J, up to a constant) ----------------------------------
    def objective(self, z: np.ndarray) -> float:
        u, t_psi, t_d = z[self.n_x:]
        return -OBJECTIVE_SCALE * (math.log(max(self.psi_limit - t_psi, 1e-300))
                                   + 3.0 * math.log(max(t_d - self.clearance, 1e-300))
                                   - 3.0 * math.log(max(self.P0 + u - self.P_min, 1e-300)))

    def objective_grad(self, z: np.ndarray) -> np.ndarray:
        u, t_psi, t_d = z[self.n_x:]
        g = np.zeros_like(z)
        g[self.n_x] = 3.0 / max(self.P0 + u - self.P_min, 1e-300)
        g[self.n_x + 1] = 1.0 / max(self.psi_limit - t_psi, 1e-300)
        g[self.n_x + 2] = -3.0 / max(t_d - self.clearance, 1e-300)
        return OBJECTIVE_SCALE * g

    # -- constraints ----------------------------------------------------------------------
    def _evaluate(self, z: np.ndarray) -> None:
        if self._cache_z is not None and np.array_equal(z, self._cache_z):
            return
        V = self.vertices(z)
        u, t_psi, t_d = z[self.n_x:]
        h = u / self.K
        # Equal segments: |x_{i+1} - x_i|^2 - h^2 = 0.
        seg = self.seg_blend @ V                                    # (K, 3)
        self.eq = np.einsum('ij,ij->i', seg, seg) - h * h
        self.eq_jac = self._to_z(self.seg_blend[:, :, None] * (2.0 * seg)[:, None, :])
        self.eq_jac[:, self.n_x] -= 2.0 * h / self.K
        # Distance samples and their central-difference gradients.
        P = self.d_blend @ V                                        # (M, 3)
        stencil = (P[:, None, :] + self._offsets[None]).reshape(-1, 3)
        d_all = self.scene.distance(np.vstack([P, stencil]))
        d = d_all[:len(P)]
        ds = d_all[len(P):].reshape(len(P), 6)
        grad = (ds[:, :3] - ds[:, 3:]) / (2.0 * GRAD_STEP)           # (M, 3)
        self.d = d
        ineq_d = d - t_d
        jac_d = self._to_z(self.d_blend[:, :, None] * grad[:, None, :])
        jac_d[:, self.n_x + 2] = -1.0
        # Chord-angle windows: cos of the angle between q_b - q_a and q_c - q_b.
        qa, qb, qc = (blend @ V for blend in self.win_blend)
        c1, c2 = qb - qa, qc - qb
        n1 = np.maximum(np.linalg.norm(c1, axis=1), 1e-12)[:, None]
        n2 = np.maximum(np.linalg.norm(c2, axis=1), 1e-12)[:, None]
        u1, u2 = c1 / n1, c2 / n2
        cos = np.einsum('ij,ij->i', u1, u2)
        self.cos = cos
        dc1 = (u2 - cos[:, None] * u1) / n1
        dc2 = (u1 - cos[:, None] * u2) / n2
        ba, bb, bc = (blend[:, :, None] for blend in self.win_blend)
        g_v = bb * (dc1 - dc2)[:, None, :] - ba * dc1[:, None, :] + bc * dc2[:, None, :]
        ineq_psi = cos - math.cos(t_psi)
        jac_psi = self._to_z(g_v)
        jac_psi[:, self.n_x + 1] = math.sin(t_psi)
        self.ineq = np.concatenate([ineq_d, ineq_psi])
        self.ineq_jac = np.vstack([jac_d, jac_psi])
        self._cache_z = z.copy()

    def eq_fun(self, z: np.ndarray) -> np.ndarray:
        self._evaluate(z)
        return self.eq

    def eq_jacobian(self, z: np.ndarray) -> np.ndarray:
        self._evaluate(z)
        return self.eq_jac

    def ineq_fun(self, z: np.ndarray) -> np.ndarray:
        self._evaluate(z)
        return self.ineq

    def ineq_jacobian(self, z: np.ndarray) -> np.ndarray:
        self._evaluate(z)
        return self.ineq_jac

    def bounds(self) -> List[Tuple[Optional[float], Optional[float]]]:
        u_lo = self.P_min - self.P0 + _MARGIN
        u_hi = self.P_max - self.P0 - _MARGIN
        d_hi = self.prefix_min_d if math.isfinite(self.prefix_min_d) else None
        return [(None, None)] * self.n_x + [
            (u_lo, u_hi), (0.0, self.psi_limit - _MARGIN), (self.clearance + _MARGIN, d_hi)]

    def start_point(self, interior: np.ndarray) -> np.ndarray:
        """Return z at the resampled input with t_psi, t_d at its surrogate max and min."""
        seg = np.diff(np.vstack([self.anchor, interior, self.goal]), axis=0)
        u = float(np.sum(np.linalg.norm(seg, axis=1)))
        z = self.pack(interior, u, 0.0, 0.0)
        self._cache_z = None
        self._evaluate(z)
        t_psi = float(np.arccos(np.clip(np.min(self.cos), -1.0, 1.0)))
        t_d = float(min(np.min(self.d), self.prefix_min_d))
        self._cache_z = None
        u_bounds = self.bounds()[self.n_x]
        z[self.n_x] = float(np.clip(u, u_bounds[0], u_bounds[1]))
        z[self.n_x + 1] = min(t_psi, self.psi_limit - 2 * _MARGIN)
        z[self.n_x + 2] = max(t_d, self.clearance + 2 * _MARGIN)
        return z


def _acceptable(before: PathMetrics, after: PathMetrics, clearance: float,
                body: bool = True) -> Optional[str]:
    """
    Return None when ``after`` may replace ``before``, else the reason it may not.

    ``body`` False skips the whole-body clearance (a cheap first check without it).
    """
    if not after.feasible and before.feasible:
        return 'refined path violates a constraint'
    for flag in ('psi_ok', 'clearance_ok', 'length_ok', 'platform_ok'):
        if getattr(before, flag) and not getattr(after, flag):
            return 'refined path loses %s' % flag
    if not after.J >= before.J:
        return 'refined J %.4f < input J %.4f' % (after.J, before.J)
    body_before, body_after = before.min_body_clearance, after.min_body_clearance
    if body:
        if not body_after > clearance and not body_after >= body_before:
            return 'refined whole-body clearance %.3f <= %.3f' % (body_after, clearance)
    return None


def refine_path(problem: PlanningProblem, path: np.ndarray,
                before: Optional[PathMetrics] = None,
                cancel: Optional[Callable[[], bool]] = None,
                max_iter: int = MAX_ITER, time_limit_ms: float = TIME_LIMIT_MS,
                steps_per_link: Optional[int] = None) -> RefineResult:
    """
    Move the points of a path to maximise J of Eq. 8 under its three constraints.

    Parameters
    ----------
    problem : PlanningProblem
        Scene, limits (``psi_limit_deg``, ``clearance``, length bounds) and arm.
    path : ndarray, shape (K, 3)
        The whole path: start point, straight feed along +X, planned part, goal.
    before : PathMetrics, optional
        ``evaluate_path(problem, path, body=True)`` if already known (saves one evaluation).
    cancel : callable, optional
        Returns True to stop; checked at every function evaluation of the optimiser. A
        cancelled refinement returns the input.
    max_iter : int
        SLSQP iteration cap.
    time_limit_ms : float
        Wall-time cap of the optimisation (the verification comes on top); the last iterate
        is verified.
    steps_per_link : int, optional
        Segments per link length of the resampling (default :data:`STEPS_PER_LINK`).

    Returns
    -------
    RefineResult
        Never raises: a degenerate or infeasible input comes back unchanged with a reason.

    """
    started = time.perf_counter()
    path_in = np.asarray(path, dtype=float) if path is not None else np.zeros((0, 3))

    def keep(reason: str, metrics: Optional[PathMetrics], iterations: int = 0) -> RefineResult:
        return RefineResult(path=path_in, metrics=metrics, metrics_before=metrics,
                            improved=False, reason=reason, iterations=iterations,
                            refine_ms=(time.perf_counter() - started) * 1e3)

    try:
        if path_in.ndim != 2 or path_in.shape[1:] != (3,) or len(path_in) < 2 or \
                not np.all(np.isfinite(path_in)):
            return keep('not refined: the path must be a finite (K, 3) array, K >= 2', before)
        if before is None:
            before = evaluate_path(problem, path_in, body=True)
        if not before.feasible:
            return keep('not refined: the input fails a constraint of Eq. 8', before)
        if not math.isfinite(before.J):
            # No obstacle in reach (d_obs = inf): J has no finite maximum.
            return keep('not refined: J of the input is not finite', before)
        with np.errstate(invalid='ignore', over='ignore', divide='ignore'):
            return _refine_feasible(problem, path_in, before, cancel, max_iter, time_limit_ms,
                                    steps_per_link or STEPS_PER_LINK, started, keep)
    except Exception as error:   # never raise: the input is always a valid answer
        return keep('not refined: %s: %s' % (type(error).__name__, error), before)


def _refine_feasible(problem, path_in, before, cancel, max_iter, time_limit_ms, steps,
                     started, keep) -> RefineResult:
    """Run the optimisation and the verification of :func:`refine_path` (feasible input)."""
    cfg = problem.config
    if problem.committed is None:
        anchor_index = _anchor_index(path_in, problem.straight_length)
    else:
        # The whole committed prefix is fixed: the planned part begins at the junction.
        fixed = problem.prefix
        anchor_index = len(fixed) - 1
        if len(path_in) <= len(fixed) or \
                not np.array_equal(path_in[:len(fixed)], fixed):
            return keep('not refined: the path does not begin with the committed prefix',
                        before)
    prefix = path_in[:anchor_index + 1]
    planned = path_in[anchor_index:]
    planned_length = path_length(planned)
    chord = float(np.linalg.norm(planned[-1] - planned[0]))
    if planned_length <= 1e-9 or chord <= 1e-9:
        return keep('not refined: no planned part after the straight feed', before)
    h_target = cfg.robot.link_length / steps
    count = max(int(round(planned_length / h_target)), 2 * steps)
    interior0 = _resample(planned, count)[1:-1]
    prefix_min_d = float(np.min(problem.scene.segment_distance(prefix[:-1], prefix[1:], 0.01))) \
        if len(prefix) >= 2 else float('inf')
    sur = _Surrogate(problem, planned[0].copy(), planned[-1].copy(), count,
                     path_length(prefix), prefix_min_d, steps)
    z0 = sur.start_point(interior0)
    deadline = started + time_limit_ms / 1e3
    state = {'iterations': 0, 'last': z0.copy()}

    def check(z: np.ndarray) -> None:
        if cancel is not None and cancel():
            raise _Stop(True)
        if time.perf_counter() > deadline:
            raise _Stop(False)

    def callback(z: np.ndarray) -> None:
        state['iterations'] += 1
        state['last'] = np.array(z, copy=True)
        check(z)

    def guarded(function):
        def wrapped(z):
            check(z)
            return function(z)
        return wrapped

    note = ''
    # Imported here for start-up time: scipy.optimize takes ~0.7 s to import and only a
    # refinement (refine = true, off by default) needs it.
    from scipy.optimize import minimize
    try:
        with _single_blas_thread():
            solution = minimize(
                guarded(sur.objective), z0, jac=sur.objective_grad, method='SLSQP',
                bounds=sur.bounds(), callback=callback,
                constraints=[{'type': 'eq', 'fun': sur.eq_fun, 'jac': sur.eq_jacobian},
                             {'type': 'ineq', 'fun': sur.ineq_fun,
                              'jac': sur.ineq_jacobian}],
                options={'maxiter': int(max_iter), 'ftol': FTOL})
        z_best = solution.x
        note = 'SLSQP: %s' % solution.message
    except _Stop as stop:
        if stop.cancelled:
            return keep('not refined: cancelled by the caller', before, state['iterations'])
        z_best = state['last']
        note = 'time limit after %d iterations' % state['iterations']
    if not np.all(np.isfinite(z_best)):
        return keep('not refined: the optimiser diverged', before, state['iterations'])
    reason = ''
    for factor in (1.0,) + BACKOFF:
        if cancel is not None and cancel():
            return keep('not refined: cancelled by the caller', before, state['iterations'])
        z = z0 + factor * (z_best - z0)
        candidate = np.vstack([prefix, sur.path(z)[1:]])
        quick = evaluate_path(problem, candidate, body=False)
        reason = _acceptable(before, quick, cfg.robot.clearance, body=False)
        if reason is not None:
            continue
        after = evaluate_path(problem, candidate, body=True)
        reason = _acceptable(before, after, cfg.robot.clearance)
        if reason is None and problem.committed is not None and \
                not first_step_in_range(problem, candidate):
            reason = 'the refined junction leaves the selection range'
        if reason is None:
            backed = '' if factor == 1.0 else '; backed off to %g' % factor
            how = '%s; %d segments of %.3f%s' % (note, count, z[sur.n_x] / count, backed)
            return RefineResult(path=candidate, metrics=after, metrics_before=before,
                                improved=True, reason='refined (%s)' % how,
                                iterations=state['iterations'],
                                refine_ms=(time.perf_counter() - started) * 1e3)
    return keep('not refined: %s (%s)' % (reason, note), before, state['iterations'])


def plot_J_vs_time(entries: Sequence[Tuple[str, float, float]], filename: str,
                   title: str = 'J x 100 against planning time') -> str:
    """
    Plot J x 100 (Eq. 8) against planning time for several planners to a PNG file.

    Parameters
    ----------
    entries : sequence of (name, ms, J100)
        One point per planner: its name, its planning time in milliseconds and its score
        100 J of Eq. 8 (0 for an infeasible path).
    filename : str
        Output image (format from the extension).
    title : str
        Figure title.

    Returns
    -------
    str
        The file written.

    """
    # Imported here for start-up time: matplotlib is optional and slow to import.
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9.0, 4.5))
    markers = 'osD^vP*Xh<>p'
    try:
        # A legend, not labels at the points: infeasible planners all sit at J = 0.
        for k, (name, ms, J100) in enumerate(entries):
            ax.scatter([max(float(ms), 1e-3)], [float(J100)], s=40,
                       marker=markers[k % len(markers)], label=str(name))
        ax.legend(fontsize=7, loc='upper left', bbox_to_anchor=(1.01, 1.0))
        ax.set_xscale('log')
        ax.set_xlabel('planning time (ms, log scale)')
        ax.set_ylabel('J x 100 (Eq. 8)')
        ax.set_title(title)
        ax.grid(True, which='both', alpha=0.3)
        fig.tight_layout()
        fig.savefig(filename, dpi=120)
    finally:
        plt.close(fig)
    return filename
