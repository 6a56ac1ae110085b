"""
Max psi and whole-body clearance of a follow-the-leader motion from its chord family.

Why a one-parameter problem
---------------------------
While the platform stays on its straight feed (``platform_ok``, see :mod:`mpemda_ros.follow`),
joint 0 rides the rail, which is the extended path itself (the straight run prepended
behind the start continues the path's own straight feed), and joint i+1 is ``n(s_i)``:
the parameter at which the sphere of radius L about ``p(s_i)`` first meets the path beyond
``s_i``. Every link at every instant is therefore a *chord* of the extended path::

    C(s) = [p(s), p(n(s))]

and link i+1 (joint i to joint i+1) sweeps the chords with ``s`` in
``[s_i(0), s_i(feed_end)] = [i L, s_i(feed_end)]`` (``s_i`` grows with the feed). So:

* the link poses of the whole motion are the chords over the union of these N intervals;
* the deflection at joint i >= 1 (between links i and i+1, Eq. 1: ``cos psi = cos alpha cos
  theta`` is the angle between the two link axes) is the angle ``g(s)`` between ``C(s)``
  and ``C(n(s))`` at ``s = s_{i-1}``, over the union of ``[j L, s_j(feed_end)]``,
  j = 0..N-2; the deflection of link 1 against the platform axis +X is the angle ``h(s)``
  between +X and ``C(s)`` over ``[0, s_0(feed_end)]``.

Max psi and the whole-body clearance are then one-dimensional problems in ``s``: N times
fewer samples than the (feed x joint) motion of :func:`mpemda_ros.follow.compute_motion`
and no sequential chain over the links (two vectorized next-joint steps for all samples).

Sampling. A uniform grid of step ``param_step``, plus the *events* where ``g`` and ``h``
have their kinks (``s``, ``n(s)`` or ``n(n(s))`` on a path vertex; the preimages under
``n`` are solved exactly on every segment and verified), plus a dense fill around every
local maximum within :data:`PEAK_WINDOW_DEG` of the largest. The clearance is the branch
and bound of :func:`mpemda_ros.follow.body_clearance` on the one-link "motion" ``s ->
C(s)`` (the path parameters bound the travel of both chord ends), refined with the exact
chord between samples.

Where the follow-the-leader motion jumps (a hairpin brings the path back within L of a
joint, so that ``s_i`` leaps forward), the interval contains chords that no link occupies:
the sweep then over-estimates max psi and under-estimates the clearance, both on the safe
side. When the platform would leave its straight feed the chord family does not hold, and
:func:`sweep_limits` falls back to the sampled motion.
"""

import dataclasses
import math
from typing import Any, List, Optional, Tuple

from mpemda_ros import kernels
from mpemda_ros.follow import (_clearance, _ExtendedPath, _feed_end, _reach_goal,
                               _refine_peaks, ArmModel, compute_motion)
import numpy as np

#: Local maxima of psi within this many degrees of the largest sample are refined.
PEAK_WINDOW_DEG = 0.5
#: Samples filled between the neighbours of every refined maximum.
PEAK_POINTS = 24
#: Cap of the refined maxima.
PEAK_COUNT = 12
#: Grid samples per initial block of the clearance's branch and bound, and pieces of each
#: chord there: finer initial cells than the motion's (whole links), hence fewer levels.
CLEARANCE_BLOCK = 8
CLEARANCE_PIECES = 4
_COARSE_FEED = 0.5     # feed grid that brackets feed_end (Illinois does the rest)
_EVENT_TOL = 1e-9      # a preimage must map to its target within this (relative)


@dataclasses.dataclass(frozen=True)
class Sweep:
    """
    Max psi and whole-body clearance over a follow-the-leader motion.

    Attributes
    ----------
    max_psi_deg : float
        Largest joint deflection over the motion, degrees.
    max_psi_joint : ndarray, shape (3,)
        Where that deflection occurs (the joint between the two links).
    min_body_clearance : float
        Guaranteed lower bound of the link-to-obstacle distance over the motion (nan
        without a scene, inf in an empty scene, negative on contact).
    platform_ok : bool
        The platform stays on its straight feed (else the values come from the sampled
        motion, ``exact`` False).
    feed_end : float
        Feed at which the tip reaches the goal.
    platform_travel : float
        ``feed_end - N L``.
    exact : bool
        True when the chord family holds (``platform_ok``); False: fallback to
        :func:`mpemda_ros.follow.compute_motion`.
    samples : int
        Chords evaluated for max psi (grid, events and peak fill).
    tip_error : float
        How far the tip is from the goal at ``feed_end`` (along the path; the distance for
        the sampled fallback): ~1e-13 when the motion ends on the goal, more than
        :data:`mpemda_ros.follow.TIP_TOLERANCE` where the chord construction jumps over it
        (the path comes back within L of a joint): then no motion ends on the goal.

    """

    max_psi_deg: float
    max_psi_joint: np.ndarray
    min_body_clearance: float
    platform_ok: bool
    feed_end: float
    platform_travel: float
    exact: bool
    samples: int
    tip_error: float = 0.0


class _Chords:
    """Points, next joints and chord axes of an extended path, vectorized over ``s``."""

    def __init__(self, ext: _ExtendedPath) -> None:
        self.ext = ext
        self.marks = ext.cum[1:-1]
        self.nseg = len(ext.seg_len)

    def point(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return the segment (M,) and the position (3, M) at the path parameters s (M,).

        Components first (contiguous rows for the chain step of the extended path).
        """
        p = np.empty((3, len(s)))
        k, p[0], p[1], p[2] = kernels.path_point(s, self.marks, self.ext._segs)
        return k, p

    def follow(self, s: np.ndarray, p: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``n(s)`` (M,), ``p(n(s))`` (3, M) and its segment (M,) for p (3, M) at s."""
        out = np.empty_like(p)
        k1, s1, out[0], out[1], out[2] = self.ext._step(self.ext._start(s), p[0], p[1], p[2])
        return s1, out, k1

    def heads(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return ``p(s)`` (M, 3), ``n(s)`` (M,), ``p(n(s))`` (M, 3) and its segment (M,)."""
        p = self.point(s)[1]
        s1, p1, k1 = self.follow(s, p)
        return p.T, s1, p1.T, k1

    def one_link(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Return the chord "motion" at s: params (M, 2) and joints (M, 2, 3)."""
        p = self.point(s)[1]
        s1, p1, _ = self.follow(s, p)
        return np.stack([s, s1], axis=1), np.stack([p.T, p1.T], axis=1)

    def preimages(self, targets: np.ndarray) -> np.ndarray:
        """
        Return every s < target with ``n(s) = target`` (E,), for targets (T,).

        On each segment ``|a + t u - p(target)|^2 = L^2`` is a quadratic in t; its roots in
        the segment are candidates (:func:`mpemda_ros.kernels.sphere_crossing`), kept when
        the next joint of the candidate is the target (the *first* meeting of the sphere).
        The smaller roots of every target and segment come first, then the larger ones.
        """
        if targets.size == 0:
            return np.empty(0)
        ext = self.ext
        l2 = ext.arm.link_length ** 2
        impl = kernels.compiled()
        if impl is not None:
            out = np.empty(2 * targets.size * self.nseg)
            count = impl.chord_preimages(kernels.c_array(targets), self.nseg, self.marks,
                                         ext._cum_ext, ext._skip, ext._verts, ext._segs, l2,
                                         _EVENT_TOL, out)
            return out[:count]
        q = self.point(targets)[1][:, :, None]                     # (3, T, 1)
        a = ext._segs[:, :self.nseg]                               # the real segments
        goal = targets[:, None]
        found = [kernels.sphere_crossing(a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7],
                                         q[0], q[1], q[2], l2, goal, sign)
                 for sign in (-1.0, 1.0)]
        cand = np.concatenate([s[ok] for s, ok in found])
        if cand.size == 0:
            return cand
        goal = np.concatenate([np.broadcast_to(goal, ok.shape)[ok] for _, ok in found])
        s1 = self.follow(cand, self.point(cand)[1])[0]
        return cand[np.abs(s1 - goal) <= _EVENT_TOL * np.maximum(1.0, np.abs(goal))]


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Return the angles (M,) between the columns of u and v (3, M) (kernels.chord_angle)."""
    return kernels.chord_angle(u[0], u[1], u[2], v[0], v[1], v[2])


def _union(intervals: List[Tuple[float, float]]) -> List[Tuple[float, float]]:
    """Return the union of closed intervals as sorted disjoint intervals."""
    out: List[Tuple[float, float]] = []
    for lo, hi in sorted(intervals):
        if out and lo <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


def _inside(s: np.ndarray, parts: List[Tuple[float, float]]) -> np.ndarray:
    """Return the mask (M,) of the samples s (M,) that lie in one of the intervals."""
    mask = np.zeros(s.shape, dtype=bool)
    for lo, hi in parts:       # one or a few intervals
        mask |= (s >= lo) & (s <= hi)
    return mask


def _deflections(chords: _Chords, s: np.ndarray, psi_parts: List[Tuple[float, float]],
                 first_end: float) -> Tuple[np.ndarray, ...]:
    """
    Return the largest deflection (M,) at every sample, where it is, and the chord.

    ``g(s)`` (angle of C(s) and C(n(s)), joint n(s)) inside ``psi_parts``, ``h(s)``
    (angle of +X and C(s), joint p(s)) for s <= ``first_end``; -inf elsewhere. Returns
    the deflection, a mask (M,) true where it is h (at ``p(s)``, else at ``p(n(s))``), and
    the chord C(s) as ``p(s)`` (3, M), ``n(s)`` (M,) and ``p(n(s))`` (3, M) for the
    clearance (:meth:`_Chords.one_link`).
    """
    inside = _inside(s, psi_parts)
    ext = chords.ext
    impl = kernels.compiled()
    if impl is not None:
        out = np.empty((9, len(s)))
        impl.chord_deflections(kernels.c_array(s), inside, first_end, chords.marks,
                               ext._cum_ext, ext._skip, ext._verts, ext._segs,
                               ext.arm.link_length ** 2, out)
        return out[0], out[1] > 0.0, out[2:5], out[5], out[6:9]
    p = chords.point(s)[1]
    s1, p1, _ = chords.follow(s, p)
    p2 = chords.follow(s1, p1)[1]
    key, at_h = kernels.deflection(p[0], p[1], p[2], p1[0], p1[1], p1[2], p2[0], p2[1],
                                   p2[2], inside, s, first_end)
    return key, at_h, p, s1, p1


def _goal_feed(ext: _ExtendedPath) -> float:
    """
    Return the feed at which the tip reaches the goal (nan when it never does).

    In closed form by the chain run backward from the goal
    (:meth:`mpemda_ros.follow._ExtendedPath.rail_feed_at_goal`) when joint 0 ends on its
    rail, else by the root finder: the tip parameter is continuous and increasing in the
    feed, below the goal at feed 0 (the arm lies behind the start) and at or beyond it at
    feed P_long while joint 0 stays on the path (arc >= chord), so [0, P_long] brackets the
    root (Illinois, 1e-13).
    """
    feed = ext.rail_feed_at_goal()
    if feed is not None:
        return feed
    hi = ext.path_length
    f_hi = ext.tip_param(hi) - ext.total
    if not f_hi >= 0.0:
        try:
            return _reach_goal(ext, _COARSE_FEED)[4]
        except ValueError:
            return math.nan
    lo, f_lo = 0.0, -ext.path_length
    # The root is usually within one link of P_long: a narrower bracket saves iterations.
    near = hi - ext.arm.link_length
    if near > 0.0:
        f_near = ext.tip_param(near) - ext.total
        if f_near < 0.0:
            lo, f_lo = near, f_near
        else:
            hi, f_hi = near, f_near
    if f_hi == 0.0:
        return hi
    return _feed_end(ext, lo, hi, f_lo, f_hi)


def sweep_limits(path: Any, arm: ArmModel = ArmModel(), straight_length: float = 7.0,
                 scene: Optional[Any] = None, *, param_step: float = 0.02,
                 spacing: float = 0.02,
                 clearance_threshold: Optional[float] = None, subsample: int = 1) -> Sweep:
    """
    Return max psi and the whole-body clearance of a path's follow-the-leader motion.

    Parameters
    ----------
    path : array_like, shape (K, 3)
        From the start point (through the straight feed) to the goal.
    arm : ArmModel
        Number and length of the links.
    straight_length : float
        Length of the platform's straight feed beyond the start (7 in the paper).
    scene : object with ``distance(points (M, 3)) -> (M,)``, optional
        When given, the whole-body clearance is computed (else nan).
    param_step : float
        Spacing of the uniform grid in the path parameter (events and the peak fill are
        added, module docstring).
    spacing : float
        Resolution of the clearance bound along the links (see
        :func:`mpemda_ros.follow.body_clearance`).
    clearance_threshold : float, optional
        Stop refining the clearance once it is certain to be above this.
    subsample : int
        > 1: only every ``subsample``-th sample of the uniform grid, no events, no peak
        fill and no clearance: a quick lower bound of the full sweep's max psi (its samples
        are a subset of the full sweep's), for pruning. Falls back to a coarse sampled
        motion (exact poses) where the chord family does not hold.

    Returns
    -------
    Sweep

    Raises
    ------
    ValueError
        Invalid path or parameters, or the tip never reaches the goal.

    """
    if not (math.isfinite(param_step) and param_step > 0):
        raise ValueError(f'param_step must be finite and > 0, got {param_step!r}')
    if not (math.isfinite(straight_length) and straight_length >= 0):
        raise ValueError(f'straight_length must be finite and >= 0, got {straight_length!r}')
    ext = _ExtendedPath(path, arm)
    nl, length, n = arm.arm_length, arm.link_length, arm.num_links
    feed_end = _goal_feed(ext)
    travel = feed_end - nl
    subsample = int(subsample)
    if subsample < 1:
        raise ValueError(f'subsample must be >= 1, got {subsample!r}')
    if not travel <= min(straight_length, ext.straight_run) + 1e-9:
        if subsample > 1:
            motion = compute_motion(path, arm, straight_length,
                                    feed_step=param_step * subsample, refine=False)
        else:
            motion = compute_motion(path, arm, straight_length, scene=scene, spacing=spacing,
                                    clearance_threshold=clearance_threshold)
        return Sweep(max_psi_deg=motion.max_psi_deg, max_psi_joint=motion.max_psi_joint,
                     min_body_clearance=motion.min_body_clearance,
                     platform_ok=motion.platform_ok, feed_end=motion.feed_end,
                     platform_travel=motion.platform_travel, exact=False,
                     samples=int(motion.psi.size), tip_error=motion.tip_error)
    end = ext.params_at(feed_end)                                    # s_i(feed_end), N+1
    tip_error = abs(float(end[-1]) - ext.total)
    link_parts = _union([(i * length, max(i * length, float(end[i]))) for i in range(n)])
    psi_parts = _union([(j * length, max(j * length, float(end[j])))
                        for j in range(n - 1)])
    first_end = float(end[0])
    chords = _Chords(ext)
    grids = [np.linspace(lo, hi, max(int(math.ceil((hi - lo) / param_step)), 1) + 1)
             for lo, hi in link_parts]
    if scene is None:
        # Up to 2 L before the end of the straight run (the rail and the path's own feed
        # along +X) both chords of a sample lie on it: psi is 0 there (the samples would
        # give rounding noise, ~1e-8 rad), so they are left out of the maximum. (The
        # clearance needs every chord: not with a scene.)
        straight = nl + ext.straight_run - 2.0 * length
        kept = [grid[grid >= straight] for grid in grids]
        if any(len(grid) for grid in kept):
            grids = kept
    if subsample > 1:
        s = np.unique(np.concatenate([grid[::subsample] for grid in grids]))
        key, at_h, tails, _, heads = _deflections(chords, s, psi_parts, first_end)
        best = int(np.argmax(key))
        return Sweep(max_psi_deg=float(np.degrees(key[best])),
                     max_psi_joint=(tails if at_h[best] else heads)[:, best].copy(),
                     min_body_clearance=math.nan,
                     platform_ok=True, feed_end=float(feed_end), platform_travel=float(travel),
                     exact=True, samples=int(len(s)), tip_error=tip_error)
    # Kinks of g and h: s, n(s) or n(n(s)) on a vertex (the preimages of the vertices).
    vertex = ext.cum[1:-1]
    once = chords.preimages(vertex)
    events = np.concatenate([vertex, once, chords.preimages(once),
                             [first_end], [hi for _, hi in psi_parts]])
    s = np.concatenate(grids + [events[_inside(events, link_parts)]])
    s = np.unique(s)
    found = _deflections(chords, s, psi_parts, first_end)
    # Dense fill around every local maximum close to the largest (kinks and smooth peaks).
    top = float(found[0].max())
    near = int(np.count_nonzero(found[0] >= top - math.radians(PEAK_WINDOW_DEG)))
    extra = _refine_peaks(s, found[0], min(max(near, 1), PEAK_COUNT), PEAK_POINTS)
    extra = extra[_inside(extra, link_parts)]
    if extra.size:
        more = _deflections(chords, extra, psi_parts, first_end)
        s = np.concatenate([s, extra])
        found = tuple(np.concatenate([a, b], axis=-1) for a, b in zip(found, more))
    key, at_h, tails, head_s, heads = found
    best = int(np.argmax(key))
    clearance = math.nan
    if scene is not None:
        clearance = math.inf
        # The chords of the samples (their ends are known from the deflections), sorted;
        # the grid of each part holds its end points.
        values, first = np.unique(s, return_index=True)
        for lo, hi in link_parts:      # one interval unless the arm is longer than its path
            index = first[(values >= lo) & (values <= hi)]
            grid = s[index]
            params = np.stack([grid, head_s[index]], axis=1)
            joints = np.stack([tails[:, index].T, heads[:, index].T], axis=1)
            clearance = min(clearance, _clearance(
                scene, joints, params, spacing, clearance_threshold,
                sampler=(grid, params, chords.one_link), block=CLEARANCE_BLOCK,
                pieces=CLEARANCE_PIECES))
    return Sweep(max_psi_deg=float(np.degrees(key[best])),
                 max_psi_joint=(tails if at_h[best] else heads)[:, best].copy(),
                 min_body_clearance=clearance, platform_ok=True, feed_end=float(feed_end),
                 platform_travel=float(travel), exact=True, samples=int(len(s)),
                 tip_error=tip_error)
