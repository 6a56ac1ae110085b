"""
The search of one step over its selection ranges (the caps of Eq. 9-17).

A selection range is a cap of directions: the points ``origin + length * v`` with
angle(v, axis) <= half-angle (ES: Eq. 10-14, VS: one cap per admissible n_{w+1}, Eq.
15-17). A step takes the point of minimum potential E (Eq. 7) on it:

1. the grid: an evenly spread candidate set (:func:`mpemda_ros.selection.cap_local`)
   evaluated in one call; candidates inside the clearance count only when none is free;
2. the refinement: two finer patches about the best grid direction, inside the cap
   (:func:`patch_local`), so that results do not hinge on the grid;
3. the segment checks: the segment from the current point to the choice must keep the
   clearance too (:data:`SEGMENT_SAMPLES` samples); if the refined point's is blocked the
   grid choice is taken, and if that one is blocked too the fallback takes the grid
   candidate of least E whose segment is clear.

The searches are generators (*search generators*): they yield their point requests and
are sent the answers (:func:`serve`), so that a batch can answer the requests of many
walks with one ``scene.distance`` call. Every search works row by row over a leading
axis of caps (one row's choice depends on its own row only), so a batch stacks the caps
of all its walks into one search. A walk run alone, whose requests its own field answers,
takes the whole search in one compiled call instead (:func:`search_alone`), the same
choice to the bit.
"""

import functools
import math
from typing import Optional

from mpemda_ros import kernels, selection
import numpy as np

#: Candidates per refinement patch and number of refinement rounds.
REFINE_CANDIDATES = 24
REFINE_ROUNDS = 2
#: Best candidates whose segment from the current point is checked at once.
SEGMENT_CHECKS = 8
SEGMENT_SAMPLES = kernels.SEGMENT_SAMPLES
#: Up to this many patch points in one search, the segment checks ride along with the
#: patch evaluation (one distance call fewer per step; :func:`search_caps_steps`).
SPECULATE_PATCHES = 160


class Cap:
    """One selection surface: points origin + length * v, angle(v, axis) <= half_angle."""

    __slots__ = ('axis', 'half_angle', 'length', 'n', 'gamma')

    def __init__(self, axis: np.ndarray, half_angle: float, length: float, n: float,
                 gamma: float) -> None:
        self.axis = axis
        self.half_angle = half_angle
        self.length = length
        self.n = n
        self.gamma = gamma


class Choice:
    """The point a search chose: its direction, E, d_obs, cap and whether it is free."""

    __slots__ = ('point', 'direction', 'energy', 'd_obs', 'cap', 'free')

    def __init__(self, point, direction, energy, d_obs, cap, free) -> None:
        self.point = point
        self.direction = direction
        self.energy = energy
        self.d_obs = d_obs
        self.cap = cap
        self.free = free


def serve(steps, evaluate, distance):
    """
    Run a search generator, answering its requests directly; return its value.

    A search generator yields requests ``(kind, points (..., 3), rows)`` and is sent the
    answer: for ``'eval'`` ``evaluate(points, rows)``, (E, d_obs) of shape
    ``points.shape[:-1]`` (``rows`` (R,) names the cap of each row of a (R, M, 3) stack,
    whose walk's target applies); for ``'dist'`` the ``distance`` of the points, of that
    shape; for ``'search'`` and ``'ahead'`` (``points`` then holds the arguments of
    :func:`search_caps_steps` or :func:`ahead_steps`) the value of that search. A batch
    answers these requests for many walks at once instead
    (:class:`mpemda_ros.planners.mpemda.batch.VariableStepBatch`).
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
            reply = serve(search_caps_steps(*points), evaluate, distance)
        elif kind == 'ahead':
            reply = serve(ahead_steps(*points), evaluate, distance)
        else:
            reply = distance(points.reshape(-1, 3)).reshape(points.shape[:-1])


def advance(steps, reply):
    """Send ``reply`` to a search generator; return its next request (None: it ended)."""
    try:
        return steps.send(reply)
    except StopIteration:
        return None


@functools.lru_cache(maxsize=1024)
def patch_local(half_angle: float, count: int) -> np.ndarray:
    """
    Return the refinement patches about +Z for a cap of ``count`` candidates, (P, 3).

    REFINE_ROUNDS patches of REFINE_CANDIDATES directions (their centre left out): the
    first with the grid's covering radius, each next one a third of the last.
    """
    cap_area = 2.0 * math.pi * (1.0 - math.cos(min(half_angle, math.pi)))
    radius = 1.5 * math.sqrt(cap_area / max(count, 1))
    patches = np.vstack([selection.cap_local(radius / 3.0 ** k, REFINE_CANDIDATES)[1:]
                         for k in range(REFINE_ROUNDS)])
    patches.setflags(write=False)   # cached and shared
    return patches


def surfaces(halves, count: int):
    """
    Return the (candidates, patches, cos limit) stacks of caps of the given half-angles.

    Shapes (K, count + 1, 3), (K, P, 3), (K,): the arguments ``local``, ``patch`` and
    ``cos_limit`` of :func:`search_caps_steps` for K caps, about +Z.
    """
    return (np.array([selection.cap_local(half, count) for half in halves]),
            np.array([patch_local(half, count) for half in halves]),
            np.array([math.cos(min(half, math.pi)) for half in halves]))


def norms(vectors: np.ndarray) -> np.ndarray:
    """Return the Euclidean norms of the last axis, shape vectors.shape[:-1]."""
    return np.sqrt(np.add.reduce(vectors * vectors, axis=-1))


segment_samples = kernels.segment_samples


def segments_clear_steps(origins: np.ndarray, ends: np.ndarray, clearance: float):
    """
    Return (J, S) masks of segments origins[j] -> ends[j, s] keeping the clearance.

    A search generator (:func:`serve`).
    """
    d = yield 'dist', segment_samples(origins, ends), None
    return (d > clearance).all(axis=2)


def search_caps_steps(clearance: float, origin: np.ndarray, axis: np.ndarray,
                      length: np.ndarray, local: np.ndarray, patch: np.ndarray,
                      cos_limit: np.ndarray, prefer=None, speculate: bool = False,
                      union: bool = False):
    """
    Return the choice of each of J caps: grid, refinement, segment checks (module doc).

    A search generator (:func:`serve`): the candidates of all caps are evaluated in one
    request, then the refinement patches in one, then the segment checks in one (and one
    per fallback round, rare). Its ``'eval'`` requests carry the rows (caps) of their
    points, shape (R, M, 3).

    Parameters
    ----------
    clearance : float
        Candidates with d_obs <= clearance (or whose segment comes closer) are only taken
        when the cap has no other.
    origin, axis : ndarray, shape (J, 3)
        The current point and the cap axis (need not be unit) of each cap.
    length : ndarray, shape (J,)
        Step lengths.
    local, patch : ndarray, shape (J, C + 1, 3) and (J, P, 3)
        The cap's candidate directions and its refinement patches (:func:`patch_local`)
        about +Z.
    cos_limit : ndarray, shape (J,)
        Cosine of each cap's half-angle (min pi).
    prefer : (ndarray, callable), optional
        The caps with an end-game preference and ``mask(rows, candidates (R, M, 3)) ->
        (R, M)``: when some free candidate of such a cap is preferred, only preferred ones
        are taken.
    speculate : bool
        The segment samples towards every patch point and the grid choice ride along with
        the patch evaluation, so that the segment checks need no request of their own:
        the same samples, hence the same choice, one ``scene.distance`` call fewer per
        step (worth it for a few caps, where the calls' fixed cost dominates).
    union : bool
        Search the union of the caps instead of each cap alone: their grid candidates
        compete together, and the refinement and segment checks run on the cap of the best
        one (VS's greedy rule; without ``prefer``).

    Returns
    -------
    tuple of ndarray
        point (S, 3), direction (S, 3), E (S,), d_obs (S,), free (S,) and the cap (S,) of
        each search's choice: one search per cap (S = J), or one (S = 1) for the union.

    """
    rule = kernels.rules()
    # The signatures of the compiled rules: a float clearance, the caller's origin as
    # kernels.c_array (the other arrays are this search's own or its callers' stacks).
    clearance, origin = float(clearance), kernels.c_array(origin)
    rows = np.arange(len(origin))
    # 1. The grid candidates of every cap.
    dirs = selection.rotate_local(local, axis)
    points = rule.cap_points(origin, dirs, length)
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
    # From here on one row per search: each cap, or the union of all.
    cap = rows
    if union:
        width = points.shape[1]
        points, dirs = points.reshape(1, -1, 3), dirs.reshape(1, -1, 3)
        energy, d_obs, free = energy.reshape(1, -1), d_obs.reshape(1, -1), free.reshape(1, -1)
    any_free, masked, best, *grid, grid_free = rule.cap_grid_choice(points, dirs, energy,
                                                                    d_obs, free)
    if union:
        # The rest of a union search runs on the cap of its best grid candidate.
        cap = best // width
        origin, axis, length = origin[cap], axis[cap], length[cap]
        patch, cos_limit, preferring = patch[cap], cos_limit[cap], preferring[cap]
    # 2. Refinement patches about the grid choice, inside the cap.
    pdirs = selection.rotate_local(patch, grid[1])
    inside, ppoints, request = rule.cap_patch(origin, axis, length, pdirs, cos_limit, grid[0],
                                              speculate)
    penergy, pd_obs = yield 'eval', request, cap
    if prefer is not None:
        pref = np.flatnonzero(preferring & grid_free)
        if len(pref):
            inside[pref] &= prefer[1](cap[pref], ppoints[pref])
    # 3. Segment checks: the refined, then the grid choice, then the next best grid ones.
    npatch = ppoints.shape[1]
    if speculate:
        *choice, fallback = rule.cap_speculated(inside, ppoints, pdirs, penergy, pd_obs,
                                                npatch, clearance, any_free, *grid, grid_free)
    else:
        _, _, *choice = rule.cap_refine(inside, ppoints, pdirs, penergy, pd_obs, npatch,
                                        clearance, *grid, grid_free)
        clear = np.ones((2, len(any_free)), bool)    # the refined's and the grid's
        check = np.flatnonzero(any_free)
        if len(check):
            ends = np.concatenate([choice[0][check, None], grid[0][check, None]], axis=1)
            clear[:, check] = (yield from segments_clear_steps(origin[check], ends,
                                                               clearance)).T
        *choice, fallback = rule.cap_checked(any_free, clear[0], clear[1], *choice,
                                             grid_free, *grid)
    if fallback.any():
        yield from fallback_steps(clearance, choice, np.flatnonzero(fallback), origin, points,
                                  dirs, energy, d_obs, masked, best)
    return tuple(choice) + (cap,)


def search_alone(clearance: float, origin: np.ndarray, axis: np.ndarray, length: np.ndarray,
                 local: np.ndarray, patch: np.ndarray, cos_limit: np.ndarray, impl,
                 tables) -> Optional[Choice]:
    """
    Return the choice of :func:`search_caps_steps` on one cap without preference.

    The same search, for a walk run alone whose field is the scene's (``tables``:
    ``(wt, index, params, targets, squared, continuous, cap)`` of
    :func:`mpemda_ros.kernels.scene_field`): the grid, the refinement and the segment
    checks with their field and distance requests in one compiled call
    (``impl.search_alone``), the same choice to the bit (test_cap_search). None when the
    choice needs the fallback (rare) or an axis is invalid: the caller then runs
    :func:`search_caps_steps`, which takes it or says what is wrong.
    """
    row, final = impl.search_alone(float(clearance), kernels.c_array(origin),
                                   kernels.c_array(axis), length, local, patch, cos_limit,
                                   *tables)
    if not final:
        return None
    return Choice(row[0:3], row[3:6], float(row[6]), float(row[7]), None, bool(row[8]))


def take(choice, rows, points, dirs, energy, d_obs, picks) -> None:
    """Set the choice of ``rows`` to their grid candidates ``picks`` (free ones)."""
    choice[0][rows], choice[1][rows] = points[rows, picks], dirs[rows, picks]
    choice[2][rows], choice[3][rows] = energy[rows, picks], d_obs[rows, picks]
    choice[4][rows] = True


def fallback_steps(clearance, choice, rows, origin, points, dirs, energy, d_obs, masked,
                   best):
    """
    Take the best grid candidate whose segment is clear (else keep the refined one).

    A search generator (:func:`serve`).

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
        clear = yield from segments_clear_steps(origin[rows], points[rows[:, None], order],
                                                clearance)
        clear &= finite
        found = clear.any(axis=1)
        pick = order[np.arange(len(rows)), np.argmax(clear, axis=1)]
        take(choice, rows[found], points, dirs, energy, d_obs, pick[found])
        lost = ~found
        rows, masked, order = rows[lost], masked[lost], order[lost]
        np.put_along_axis(masked, order, np.inf, axis=1)
        width = masked.shape[1]


def ahead_steps(origins: np.ndarray, axes: np.ndarray, local: np.ndarray,
                lengths: np.ndarray, groups: np.ndarray, count: int, clearance: float):
    """
    Return the best step (E, length, free) of each group of caps, or None (``count``,).

    The caps are ``origins[s] + lengths[s] v``, v in ``local[s]`` turned onto ``axes[s]``
    (shapes (S, 3), (S, 3), (S, M, 3), (S,)); ``groups`` (S,) says which of the ``count``
    groups each belongs to. The best point of a group is its free point of least E (its
    point of least E when none is free). A search generator (:func:`serve`); its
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
