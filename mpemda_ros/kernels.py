"""
The compiled hot paths: one source, run by numba when it loads, as numpy when it does not.

A plan is dominated by the fixed cost of numpy calls, not by arithmetic: a step asks a few
hundred points, and each numpy operation costs microseconds whatever its size.  The hot
paths are therefore written once, as element functions (scalars in, scalars out) built
from arithmetic, ``np.sqrt``, ``np.abs`` and the helpers :func:`vmax`, :func:`vmin`,
:func:`vfmax` and :func:`select`:

* run as numpy, an element function takes arrays and broadcasts (the helpers are
  ``np.maximum``, ``np.minimum``, ``np.fmax``, ``np.where``): this is the path without
  numba;
* compiled, the same source is taken by numba with scalar helpers of the same semantics,
  and inlined into loops (:func:`chunk_distance`: the scene distance of a chunk of points;
  :func:`follow_step`: the next joint of the follow-the-leader chain; :func:`cap_frames`:
  the frames of the selection caps; :func:`field_energy`: the fused field, d_obs and E of
  Eq. 7 of a chunk of candidates in one call, and :func:`energies`: E where d_obs is
  known; :func:`clearance_cells`, :func:`clearance_queries` and
  :func:`clearance_children`: a level of the branch and bound of the body clearance;
  :func:`segment_points` and :func:`segment_bounds`: the guaranteed distance of segments;
  :func:`chain_params` and :func:`chain_back`: the chain at one feed;
  :func:`chord_deflections` and :func:`chord_preimages`: the chord sweep;
  :func:`follow_chain`, :func:`motion_frames`, :func:`peak_key` and
  :func:`link_cosines`: the sampled motion and its invariant), with no array temporaries
  and no Python in between.

The row rules of the cap search (the grid choice, the refinement patch, the refined choice
and the segment checks of :mod:`mpemda_ros.planners.mpemda.search`: :func:`cap_points`,
:func:`cap_grid_choice`, :func:`cap_patch`, :func:`cap_refine`, :func:`cap_checked`,
:func:`cap_speculated`) are array functions instead, written once in numpy: their
element-wise arithmetic is compiled by numba as it stands, and what goes across a row is
one of the helpers :func:`row_any`, :func:`row_argmin`, :func:`row_pick`,
:func:`rows_where`, :func:`where_inf`, :func:`samples_clear`, :func:`segment_samples`:
numpy calls on the numpy path, loops of the same semantics once compiled.  :func:`rules`
returns the one or the other.  :func:`search_alone` composes those rules, the rotations and
the scene's field into the whole search of one cap, for a walk run alone (compiled only:
the numpy path runs the same rules through ``search_caps_steps``).

Both give the same bits: the same operations in the same order on IEEE doubles (numba is
run without fastmath, so nothing is reassociated or contracted into fused multiply-adds).
test/test_compiled.py holds the two equal, and the compiled functions equal to their
Python run (:func:`python_functions`).

Loading.  numba costs about 0.4 s to import and, on a cold cache, seconds to compile, so by
default (:data:`MODE_ENV` unset or ``auto``) the first call of :func:`compiled` starts a
background thread that, :data:`LOAD_DELAY_S` later, has a child process compile every
compiled function into the cache (its own GIL: compiling is tens of seconds of Python) and
then loads them from it; the numpy path serves until they are ready.  So the
first plans of a process do not share the interpreter with the import (start-up to the
first path is not slower than without numba), a single CLI plan never imports numba, and
results do not change when the switch happens.  ``wait`` loads at the first call and
blocks; ``off`` never loads.  The cache is numba's
(``cache=True``): next to this file when its folder is writable, else the user cache
folder, else ``NUMBA_CACHE_DIR`` or a folder in the temp dir; without any, compiling runs
in every process.  If numba is missing or fails, the numpy path stays, said once in the log
(logger ``mpemda_ros.kernels``) and by :func:`status`.
"""

import contextlib
import math
import os
import sys
import threading
import types
from typing import Any, Dict, Iterator, Optional, Tuple

import numpy as np

__all__ = ['MODE_ENV', 'compiled', 'load', 'mode', 'status', 'numpy_path', 'python_functions',
           'homogeneous',
           'vmax', 'vmin', 'select', 'sphere', 'cuboid', 'cylinder', 'cone',
           'incomplete_cylinder', 'chunk_distance', 'KIND_IDS', 'inside_ball', 'chord_root',
           'follow_step', 'cap_frame', 'cap_frames', 'D_MIN', 'D_CUBIC', 'D_EXP', 'F_FLOOR',
           'JUMP', 'potential', 'aim', 'energy', 'energies', 'field_energy', 'vfmax',
           'piece_bound', 'cell_bound', 'clearance_cells', 'clearance_queries',
           'clearance_children', 'rules', 'c_array', 'SEGMENT_SAMPLES', 'row_any', 'row_argmin',
           'row_pick', 'samples_clear', 'segment_samples', 'cap_points', 'cap_grid_choice',
           'cap_patch', 'cap_refine', 'cap_checked', 'cap_speculated', 'search_left',
           'unit_hypot', 'dot3', 'frame_cos_sin', 'frame_axes', 'motion_frames',
           'follow_chain', 'einsum_dot3', 'peak_key', 'link_cosines', 'link_vector',
           'next_joint', 'path_point', 'follow_on_path', 'chord_angle', 'deflection',
           'sphere_crossing', 'chord_deflections', 'chord_preimages', 'pair_bound',
           'segment_points', 'segment_bounds', 'bisect_left', 'bisect_right', 'chain_params',
           'chain_back', 'turned', 'scene_product', 'scene_field', 'search_alone']

_MODULE = sys.modules[__name__]

#: Environment variable: ``auto`` (default, load in the background), ``wait``, ``off``.
MODE_ENV = 'MPEMDA_COMPILED'


def _warn(message: str, *args: Any) -> None:
    """Log a warning on the logger ``mpemda_ros.kernels`` (the loader's, once each)."""
    # Imported here for start-up time: only the background loader ever logs.
    import logging
    logging.getLogger('mpemda_ros.kernels').warning(message, *args)


# ---------------------------------------------------------------------------------------
# Helpers: numpy's semantics on arrays, the same on scalars once compiled.
# ---------------------------------------------------------------------------------------

vmax = np.maximum
vmin = np.minimum
vfmax = np.fmax
select = np.where


def _scalar_max(a, b):
    """Return np.maximum(a, b) of two floats: NaN propagates, a tie gives ``b``."""
    if a != a:
        return a
    return a if a > b else b


def _scalar_min(a, b):
    """Return np.minimum(a, b) of two floats: NaN propagates, a tie gives ``b``."""
    if a != a:
        return a
    return a if a < b else b


def _scalar_fmax(a, b):
    """Return np.fmax(a, b) of two floats as on arrays: NaN ignored, a tie gives ``b``."""
    if b != b:
        return a
    if a != a:
        return b
    return a if a > b else b


def _scalar_select(condition, a, b):
    """Return np.where(condition, a, b) of scalars."""
    return a if condition else b


def dot3(a0, a1, a2, b0, b1, b2):
    """Return the dot product ``(a0 b0 + a1 b1) + a2 b2``, summed in the order written."""
    return (a0 * b0 + a1 * b1) + a2 * b2


def einsum_dot3(a0, a1, a2, b0, b1, b2):
    """Return the dot product as np.einsum sums 3 terms: ``(a0 b0 + a2 b2) + a1 b1``."""
    return (a0 * b0 + a2 * b2) + a1 * b1


# ---------------------------------------------------------------------------------------
# Distance kernels of the primitives in their body frames (Eq. 3-6).  Each takes body
# coordinates x, y, z (scalars, or (n, m) arrays with parameters of shape (n, 1)) and the
# tuple p of its parameters.  ``sphere`` returns the signed distance (exact outside, <= 0
# inside); the others the exact squared distance (0 inside).  The derivations are in the
# docstrings of the classes in mpemda_ros.scene.
# ---------------------------------------------------------------------------------------

def radius(x, y):
    """Return rho = sqrt(x^2 + y^2) (np.hypot is exact too, but several times slower)."""
    return np.sqrt(x * x + y * y)


def slab(z, hc):
    """Return the squared distance to the slab 0 <= z <= 2 hc: max(|z - hc| - hc, 0)^2."""
    dz = vmax(np.abs(z - hc) - hc, 0.0)
    return dz * dz


def sphere(x, y, z, p):
    """Return the signed distance to the sphere of radius p[0] about the origin."""
    return np.sqrt(x * x + y * y + z * z) - p[0]


def cuboid(x, y, z, p):
    """Return the squared distance to the box of half extents p[0:3] about the origin."""
    dx = vmax(np.abs(x) - p[0], 0.0)
    dy = vmax(np.abs(y) - p[1], 0.0)
    dz = vmax(np.abs(z) - p[2], 0.0)
    return dx * dx + dy * dy + dz * dz


def cylinder(x, y, z, p):
    """Return the squared distance to the cylinder of radius p[0], z in [0, 2 p[1]]."""
    dr = vmax(radius(x, y) - p[0], 0.0)
    return dr * dr + slab(z, p[1])


def cone(x, y, z, p):
    """
    Return the squared distance to the cone: apex at the origin, axis +z, base r at z = h.

    p = (r, h, 1 / (r^2 + h^2)).  In the meridian half-plane (rho, z) the cone is the
    triangle (0, 0), (r, h), (0, h): the minimum of the squared distances to the slant
    segment (apex to (r, h)) and to the base segment, 0 inside (z <= h, h rho <= r z).
    """
    r, h, inv_l2 = p[0], p[1], p[2]
    rho = radius(x, y)
    t = vmin(vmax((rho * r + z * h) * inv_l2, 0.0), 1.0)
    ex = rho - t * r
    ez = z - t * h
    slant = ex * ex + ez * ez
    dr = vmax(rho - r, 0.0)
    zh = z - h
    inside = (z * r >= rho * h) & (zh <= 0.0)
    return select(inside, 0.0, vmin(dr * dr + zh * zh, slant))


def incomplete_cylinder(x, y, z, p):
    """
    Return the squared distance to the incomplete cylinder (flat face at x = -a).

    p = (r, a, s = sqrt(r^2 - a^2), h / 2).  Inside the wedge s x + a |y| < 0 the distance
    is hypot(max(-a - x, 0), max(|y| - s, 0)) (the face and its edges), elsewhere
    max(rho - r, 0) (the arc); the slab adds dz^2.  A cylinder is the cut a = r, s = 0.
    """
    r, a, s, hc = p[0], p[1], p[2], p[3]
    ay = np.abs(y)
    dx = vmax(-x - a, 0.0)
    dy = vmax(ay - s, 0.0)
    dr = vmax(radius(x, y) - r, 0.0)
    return select(s * x + a * ay < 0.0, dx * dx + dy * dy, dr * dr) + slab(z, hc)


#: Kind numbers of the primitive kernels in :func:`chunk_distance`.
KIND_IDS = {'sphere': 0, 'cuboid': 1, 'cylinder': 2, 'cone': 3, 'incomplete_cylinder': 4,
            'wall': 5}


def homogeneous(points, out):
    """
    Write the homogeneous coordinates (m, 4) of points (m, 3) to out: (x, y, z, 1).

    The loop form of the numpy path's two assignments (mpemda_ros.scene: the chunks of
    the scene's product); numba compiles a loop in a tenth of the time of a slice
    assignment.
    """
    for j in range(points.shape[0]):
        out[j, 0], out[j, 1], out[j, 2], out[j, 3] = points[j, 0], points[j, 1], \
            points[j, 2], 1.0


def chunk_distance(loc, index, params, out):
    """
    Write d_obs of a chunk of points to out: the loop form of the fused evaluator.

    d_obs = max(min(sqrt(min squared distance), min signed and wall distance), 0), as the
    numpy form in mpemda_ros.scene computes it from the same kernels on blocks of rows.

    Parameters
    ----------
    loc : ndarray, shape (R, m)
        The chunk's product: body coordinates and wall distances of m points.
    index : ndarray of int64, shape (K, 4)
        Per primitive or wall: its :data:`KIND_IDS` number and the rows of loc holding its
        body x, y and z (a wall: its distance row, three times).
    params : ndarray, shape (K, 4)
        Each primitive's kernel parameters (zero-padded).
    out : ndarray, shape (m,)
        Receives the result (+inf where nothing is evaluated).

    """
    # Primitive by primitive over all points: each inner loop is one kernel, branch-free.
    m = loc.shape[1]
    sq = np.full(m, math.inf)
    out[:] = math.inf
    for k in range(index.shape[0]):
        kind = index[k, 0]
        x, y, z = loc[index[k, 1]], loc[index[k, 2]], loc[index[k, 3]]
        p = (params[k, 0], params[k, 1], params[k, 2], params[k, 3])
        if kind == 5:
            for j in range(m):
                out[j] = vmin(out[j], x[j])
        elif kind == 0:
            for j in range(m):
                out[j] = vmin(out[j], sphere(x[j], y[j], z[j], p))
        elif kind == 1:
            for j in range(m):
                sq[j] = vmin(sq[j], cuboid(x[j], y[j], z[j], p))
        elif kind == 2:
            for j in range(m):
                sq[j] = vmin(sq[j], cylinder(x[j], y[j], z[j], p))
        elif kind == 3:
            for j in range(m):
                sq[j] = vmin(sq[j], cone(x[j], y[j], z[j], p))
        else:
            for j in range(m):
                sq[j] = vmin(sq[j], incomplete_cylinder(x[j], y[j], z[j], p))
    for j in range(m):
        out[j] = vmax(vmin(np.sqrt(sq[j]), out[j]), 0.0)


# ---------------------------------------------------------------------------------------
# The potential field E = f(d_aim) - f(d_obs) (Eq. 5-8; the sections in mpemda_ros.potential)
# ---------------------------------------------------------------------------------------

#: Breakpoints and floor of Eq. 7.
D_MIN, D_CUBIC, D_EXP, F_FLOOR = 0.1, 0.8, 2.5, -100.0
#: The jump of the printed Eq. 7 at D_CUBIC (exponential minus cubic section), which
#: ``join='continuous'`` spreads linearly over (D_MIN, D_CUBIC].
JUMP = float((-18811.0 * np.exp(-9.0 * D_CUBIC) + D_CUBIC) - (
    -276.0 * D_CUBIC ** 3 + 456.0 * D_CUBIC ** 2 - 83.0 * D_CUBIC - 96.0))


def potential(d, continuous):
    """
    Return f(d) of Eq. 7: d above D_EXP, the exponential, the cubic, F_FLOOR at D_MIN.

    Every section is computed and the applying one selected (no section leaks: each
    select tests the same bounds as the printed ranges; NaN stays NaN). ``continuous`` adds
    the linear correction JUMP (d - D_MIN) / (D_CUBIC - D_MIN) to the cubic.
    """
    cubic = ((-276.0 * d + 456.0) * d - 83.0) * d - 96.0
    if continuous:
        cubic = cubic + JUMP * (d - D_MIN) / (D_CUBIC - D_MIN)
    low = select(d <= D_MIN, F_FLOOR, cubic)
    return select(d <= D_EXP, select(d <= D_CUBIC, low, -18811.0 * np.exp(d * -9.0) + d), d)


def aim(px, py, pz, tx, ty, tz, squared):
    """
    Return d_aim of Section II.C: |p - t|^2 (``squared``, as printed) or |p - t|.

    The sum is (dx^2 + dz^2) + dy^2: the order of the reference's ``np.einsum`` over the
    three coordinates, kept so that E keeps its bits.
    """
    dx, dy, dz = px - tx, py - ty, pz - tz
    s = einsum_dot3(dx, dy, dz, dx, dy, dz)
    if squared:
        return s
    return np.sqrt(s)


def energy(px, py, pz, tx, ty, tz, d_obs, squared, continuous, cap):
    """Return E = f(d_aim) - f(min(d_obs, cap)) of Eq. 7 of the point p, target t."""
    return potential(aim(px, py, pz, tx, ty, tz, squared), continuous) - \
        potential(vmin(d_obs, cap), continuous)


def energies(points, targets, d_obs, squared, continuous, cap, out):
    """
    Write E (Eq. 7) of points (M, 3) whose d_obs (M,) are known to out (M,).

    ``targets`` is (1, 3), one target for all, or (M, 3), one per point; ``cap`` bounds
    d_obs in the potential (an empty scene gives inf).
    """
    step = 1 if targets.shape[0] > 1 else 0
    for j in range(points.shape[0]):
        t = j * step
        out[j] = energy(points[j, 0], points[j, 1], points[j, 2], targets[t, 0],
                        targets[t, 1], targets[t, 2], d_obs[j], squared, continuous, cap)


def field_energy(loc, index, params, points, targets, squared, continuous, cap, out,
                 d_obs):
    """
    Write E (Eq. 7) to out and d_obs to d_obs of a chunk of points: the fused field.

    :func:`chunk_distance` of the chunk's product ``loc`` (its arguments) and then
    :func:`energies` of the points (M, 3), in one call.
    """
    chunk_distance(loc, index, params, d_obs)
    energies(points, targets, d_obs, squared, continuous, cap, out)


# ---------------------------------------------------------------------------------------
# Selection caps: the frame that turns +Z onto a cap's axis (mpemda_ros.selection).
# ---------------------------------------------------------------------------------------

def cap_frame(ax, ay, az):
    """
    Return the rotation whose third column is the unit axis: its 9 entries, by columns.

    x = unit(helper x z) with the helper e_x (e_y when z is close to e_x), y = z x x: the
    columns (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) of the frame of a non-zero axis.
    """
    norm = np.sqrt(dot3(ax, ay, az, ax, ay, az))
    ax, ay, az = ax / norm, ay / norm, az / norm
    helper_x = np.abs(ax) < 0.9
    xx = select(helper_x, 0.0, az)
    xy = select(helper_x, -az, 0.0)
    xz = select(helper_x, ay, -ax)
    xn = np.sqrt(dot3(xx, xy, xz, xx, xy, xz))
    xx, xy, xz = xx / xn, xy / xn, xz / xn
    return xx, xy, xz, ay * xz - az * xy, az * xx - ax * xz, ax * xy - ay * xx, ax, ay, az


def cap_frames(axes, out):
    """
    Write the frames (K, 3, 3) of the axes (K, 3) to out; return how many are invalid.

    An axis is invalid when it is not finite or shorter than 1e-12 (its frame is garbage).
    """
    bad = 0
    for k in range(axes.shape[0]):
        ax, ay, az = axes[k, 0], axes[k, 1], axes[k, 2]
        norm = np.sqrt(dot3(ax, ay, az, ax, ay, az))
        if not (norm >= 1e-12 and norm < math.inf):
            bad += 1
        f = cap_frame(ax, ay, az)
        out[k, 0, 0], out[k, 1, 0], out[k, 2, 0] = f[0], f[1], f[2]
        out[k, 0, 1], out[k, 1, 1], out[k, 2, 1] = f[3], f[4], f[5]
        out[k, 0, 2], out[k, 1, 2], out[k, 2, 2] = f[6], f[7], f[8]
    return bad


# ---------------------------------------------------------------------------------------
# Follow-the-leader: the next joint on the path (the chord step of mpemda_ros.follow).
# ---------------------------------------------------------------------------------------

def inside_ball(vx, vy, vz, x, y, z, l2):
    """Return whether the vertex v lies closer than L to the joint (x, y, z)."""
    dx, dy, dz = vx - x, vy - y, vz - z
    return dot3(dx, dy, dz, dx, dy, dz) < l2


def chord_root(ax, ay, az, ux, uy, uz, length, x, y, z, l2):
    """
    Return t of the next joint a + t u on a segment: the larger root of |a + t u - J| = L.

    ``|a + t u - J|^2 = L^2`` with unit u and w = a - J is ``t^2 + 2 b t + c = 0``,
    b = u.w, c = |w|^2 - L^2; the larger root -b + sqrt(b^2 - c), clipped to the segment
    [0, length] (and the discriminant at 0 against rounding).
    """
    wx, wy, wz = ax - x, ay - y, az - z
    b = dot3(ux, uy, uz, wx, wy, wz)
    c = dot3(wx, wy, wz, wx, wy, wz) - l2
    return vmin(vmax(np.sqrt(vmax(b * b - c, 0.0)) - b, 0.0), length)


def follow_step(m, x, y, z, verts, seg, l2, out):
    """
    Advance the joints x, y, z (F,) by one link: the loop form of the path's chain step.

    ``m`` (F,) is the first vertex that may end each next joint's segment; it is advanced
    in place to the first vertex at distance >= L (the sentinel always is). ``verts``
    (3, V) holds the vertex coordinates, ``seg`` (8, V - 1) the segments' start, unit
    direction, length and arc length at the start. ``out`` (4, F) receives s_next and the
    next joint's x, y, z; the next joint's segment is m - 1.
    """
    for j in range(m.shape[0]):
        m[j], out[0, j], out[1, j], out[2, j], out[3, j] = next_joint(
            m[j], x[j], y[j], z[j], verts, seg, l2)


def next_joint(m, x, y, z, verts, seg, l2):
    """
    Return the first vertex at distance >= L from m on, s_next and the next joint x, y, z.

    The scalar step of :func:`follow_step` (compiled loops only; the numpy path is
    ``mpemda_ros.follow._ExtendedPath._step``): the next joint's segment is the returned
    vertex - 1.
    """
    while inside_ball(verts[0, m], verts[1, m], verts[2, m], x, y, z, l2):
        m += 1
    k = m - 1
    t = chord_root(seg[0, k], seg[1, k], seg[2, k], seg[3, k], seg[4, k], seg[5, k],
                   seg[6, k], x, y, z, l2)
    return m, seg[7, k] + t, seg[0, k] + t * seg[3, k], seg[1, k] + t * seg[4, k], \
        seg[2, k] + t * seg[5, k]


# ---------------------------------------------------------------------------------------
# The chain at one feed (mpemda_ros.follow._ExtendedPath.params_at, rail_feed_at_goal): the
# scalar steps of the feed's root finder.  One source for two runs: compiled on arrays, or
# as Python on the path's lists (Python floats: faster than numpy scalars there).
# ---------------------------------------------------------------------------------------

def bisect_right(a, x, lo, hi):
    """Return the insertion point of x in the sorted a[lo:hi] after equal values (bisect)."""
    while lo < hi:
        mid = (lo + hi) // 2
        if x < a[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo


def bisect_left(a, x, lo, hi):
    """Return the insertion point of x in the sorted a[lo:hi] before equal values (bisect)."""
    while lo < hi:
        mid = (lo + hi) // 2
        if a[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo


def chain_params(feed, arm_length, l2, straight_run, skip, verts, dirs, lens, cum, out):
    """
    Write the path parameters of joints 0..N at one feed to ``out`` (N + 1).

    The chain of ``_ExtendedPath.chain`` for one feed: joint 0 on its rail at
    ``feed - N L`` behind the start (``verts[1]``), each next joint the first crossing of
    the L-sphere about the last one beyond it (the vertices within ``skip`` of arc are
    inside it), the larger root on its segment; no arc skip for joint 0 once it has left
    the path. ``verts``, ``dirs``, ``lens`` and ``cum`` are the extended path's vertices
    (with the sentinel), unit segment directions, lengths and vertex arc lengths.
    """
    x0, jy, jz = verts[1][0], verts[1][1], verts[1][2]
    jx = x0 + feed - arm_length
    s = min(feed, arm_length + straight_run)
    top = len(cum)
    k = max(min(bisect_right(cum, s, 0, top - 2) - 1, top - 3), 0)
    out[0] = s
    on_path = feed <= arm_length + straight_run
    for i in range(1, len(out)):
        m = bisect_left(cum, s + skip, k + 1, top) if on_path else k + 1
        on_path = True
        while True:   # the sentinel ends the walk
            p = verts[m]
            if (p[0] - jx) ** 2 + (p[1] - jy) ** 2 + (p[2] - jz) ** 2 >= l2:
                break
            m += 1
        k = m - 1
        a, u = verts[k], dirs[k]
        wx, wy, wz = a[0] - jx, a[1] - jy, a[2] - jz
        b = dot3(u[0], u[1], u[2], wx, wy, wz)
        c = dot3(wx, wy, wz, wx, wy, wz) - l2
        t = min(max(math.sqrt(max(b * b - c, 0.0)) - b, 0.0), lens[k])
        s = cum[k] + t
        out[i] = s
        jx, jy, jz = a[0] + t * u[0], a[1] + t * u[1], a[2] + t * u[2]


def chain_back(total, num_links, l2, verts, dirs, cum):
    """
    Return joint 0's path parameter when the tip is on the goal, by the chain run backward.

    Each joint's parameter is the last crossing, behind the next joint, of the L-sphere
    about it: the first vertex behind at distance >= L, then the smaller root on the
    segment from it. -1.0 when the chain does not fit behind the goal.
    """
    t = total
    k = len(cum) - 3                    # the goal ends the last real segment
    for _ in range(num_links):
        if t == cum[k + 1]:
            qx, qy, qz = verts[k + 1][0], verts[k + 1][1], verts[k + 1][2]
        else:
            qx = verts[k][0] + (t - cum[k]) * dirs[k][0]
            qy = verts[k][1] + (t - cum[k]) * dirs[k][1]
            qz = verts[k][2] + (t - cum[k]) * dirs[k][2]
        j = k
        while True:
            p = verts[j]
            if (p[0] - qx) ** 2 + (p[1] - qy) ** 2 + (p[2] - qz) ** 2 >= l2:
                break
            j -= 1
            if j < 0:
                return -1.0
        u = dirs[j]
        wx, wy, wz = p[0] - qx, p[1] - qy, p[2] - qz
        b = dot3(u[0], u[1], u[2], wx, wy, wz)
        c = dot3(wx, wy, wz, wx, wy, wz) - l2
        tau = max(-b - math.sqrt(max(b * b - c, 0.0)), 0.0)
        t, k = cum[j] + tau, j
    return t


# ---------------------------------------------------------------------------------------
# The chord sweep (mpemda_ros.sweep): the chords C(s) = [p(s), p(n(s))] of the extended
# path, the deflections between consecutive chords, and the preimages of n.  The rules
# are element functions (run as numpy by ``mpemda_ros.sweep`` on the numpy path); the
# loops take every sample through the path point, two next joints and the rule in one call
# (the numpy path's next joint is ``mpemda_ros.follow._ExtendedPath._step``).
# ---------------------------------------------------------------------------------------

def chord_angle(ux, uy, uz, vx, vy, vz):
    """
    Return the angle between u and v.

    By atan2 of ``sqrt(|u|^2 |v|^2 - (u.v)^2)`` and ``u.v`` (Lagrange's identity for the
    cross product): well conditioned at large angles, where the maximum is sought.
    """
    dot = dot3(ux, uy, uz, vx, vy, vz)
    sin2 = dot3(ux, uy, uz, ux, uy, uz) * dot3(vx, vy, vz, vx, vy, vz) - dot * dot
    return np.arctan2(np.sqrt(vmax(sin2, 0.0)), dot)


def deflection(px, py, pz, qx, qy, qz, rx, ry, rz, inside, s, first_end):
    """
    Return the larger deflection at a sample and whether it is h (Eq. 1, ``sweep``).

    p = p(s), q = p(n(s)), r = p(n(n(s))): ``g`` is the angle of the chords C(s) = q - p
    and C(n(s)) = r - q (the joint at q), counted where ``inside`` (s in the deflection
    intervals); ``h`` the angle of +X and C(s) (the joint at p, the platform's axis),
    counted for s <= ``first_end``; -inf where not counted.
    """
    c1x, c1y, c1z = qx - px, qy - py, qz - pz
    g = select(inside, chord_angle(c1x, c1y, c1z, rx - qx, ry - qy, rz - qz), -np.inf)
    # The angle of +X and C(s): u = e_x in chord_angle.
    sin2 = dot3(c1x, c1y, c1z, c1x, c1y, c1z) - c1x * c1x
    h = select(s <= first_end, np.arctan2(np.sqrt(vmax(sin2, 0.0)), c1x), -np.inf)
    at_h = h > g
    return select(at_h, h, g), at_h


def sphere_crossing(ax, ay, az, ux, uy, uz, length, start, qx, qy, qz, l2, target, sign):
    """
    Return the path parameter s and validity of a crossing of the L-sphere about q.

    On the segment a + t u (t in [0, length], arc length ``start`` at a) the crossings of
    ``|a + t u - q|^2 = L^2`` are ``t = -b -+ sqrt(b^2 - c)`` (``sign`` -1 or +1), b = u.w,
    c = |w|^2 - L^2, w = a - q; valid when real, on the segment and before ``target``
    (the parameter of q).
    """
    wx, wy, wz = ax - qx, ay - qy, az - qz
    b = dot3(wx, wy, wz, ux, uy, uz)
    c = dot3(wx, wy, wz, wx, wy, wz) - l2
    disc = b * b - c
    t = -b + sign * np.sqrt(vmax(disc, 0.0))
    s = start + t
    return s, (disc >= 0.0) & (t >= 0.0) & (t <= length) & (s < target - 1e-12)


def path_point(s, marks, seg):
    """
    Return the segment of the path parameters s and the point x, y, z on it.

    ``marks`` are the arc lengths of the inner vertices, ``seg`` as for :func:`follow_step`.
    """
    k = np.searchsorted(marks, s, side='right')
    t = s - seg[7, k]
    return k, seg[0, k] + t * seg[3, k], seg[1, k] + t * seg[4, k], seg[2, k] + t * seg[5, k]


def follow_on_path(s, x, y, z, cum, skip, verts, seg, l2):
    """Return the next joint after the joint x, y, z on the path at s: s_next, x, y, z."""
    m = search_left(cum, s + skip)      # _ExtendedPath._start
    _, s1, x1, y1, z1 = next_joint(m, x, y, z, verts, seg, l2)
    return s1, x1, y1, z1


def chord_deflections(s, inside, first_end, marks, cum, skip, verts, seg, l2, out):
    """
    Write the deflection of every sample s (M,) into ``out`` (9, M) (``sweep._deflections``).

    Rows: the deflection, 1.0 where it is h, p(s) (3 rows), n(s) and p(n(s)) (3 rows).
    ``marks`` are the inner vertices' arc lengths, ``cum`` the vertices' (with the
    sentinel), ``skip`` the arc a next joint lies beyond; ``verts`` and ``seg`` as for
    :func:`follow_step`.
    """
    for j in range(s.shape[0]):
        _, px, py, pz = path_point(s[j], marks, seg)
        s1, qx, qy, qz = follow_on_path(s[j], px, py, pz, cum, skip, verts, seg, l2)
        _, rx, ry, rz = follow_on_path(s1, qx, qy, qz, cum, skip, verts, seg, l2)
        key, at_h = deflection(px, py, pz, qx, qy, qz, rx, ry, rz, inside[j], s[j], first_end)
        out[0, j], out[1, j] = key, 1.0 if at_h else 0.0
        out[2, j], out[3, j], out[4, j] = px, py, pz
        out[5, j], out[6, j], out[7, j], out[8, j] = s1, qx, qy, qz


def chord_preimages(targets, nseg, marks, cum, skip, verts, seg, l2, tol, out):
    """
    Write every s < target with n(s) = target into ``out``; return their count.

    ``sweep._Chords.preimages`` in one call, in its order (the smaller crossings of every
    target and segment first): the crossings of the L-sphere about each target's point on
    the ``nseg`` real segments, kept when the next joint of the crossing is the target to
    the relative tolerance ``tol``.  ``out`` holds at least 2 T nseg values.
    """
    count = 0
    for sign in (-1.0, 1.0):
        for i in range(targets.shape[0]):
            goal = targets[i]
            _, qx, qy, qz = path_point(goal, marks, seg)
            for k in range(nseg):
                cand, ok = sphere_crossing(seg[0, k], seg[1, k], seg[2, k], seg[3, k],
                                           seg[4, k], seg[5, k], seg[6, k], seg[7, k],
                                           qx, qy, qz, l2, goal, sign)
                if not ok:
                    continue
                _, px, py, pz = path_point(cand, marks, seg)
                s1 = follow_on_path(cand, px, py, pz, cum, skip, verts, seg, l2)[0]
                if abs(s1 - goal) <= tol * vmax(1.0, abs(goal)):
                    out[count] = cand
                    count += 1
    return count


# ---------------------------------------------------------------------------------------
# The guaranteed distance of segments (mpemda_ros.scene.Scene.segment_distance): equally
# spaced samples of each segment, and the bound between neighbours of a 1-Lipschitz d_obs.
# ---------------------------------------------------------------------------------------

def pair_bound(da, db, delta):
    """Return the least d_obs between two samples ``delta`` apart at distances da, db."""
    return 0.5 * ((da + db) - delta)


def segment_points(a, b, counts, out):
    """Write ``counts[i]`` equally spaced samples of each segment a[i] -> b[i] into ``out``."""
    row = 0
    for i in range(a.shape[0]):
        gaps = vmax(counts[i] - 1, 1)
        for j in range(counts[i]):
            t = j / gaps
            out[row, 0] = lerp(a[i, 0], b[i, 0], t)
            out[row, 1] = lerp(a[i, 1], b[i, 1], t)
            out[row, 2] = lerp(a[i, 2], b[i, 2], t)
            row += 1


def segment_bounds(d, counts, delta, lower, upper):
    """
    Write each segment's lower bound of d_obs and its least sampled distance.

    ``d`` holds the distances of :func:`segment_points`' samples, ``delta`` (S,) each
    segment's gap; the bound is the least :func:`pair_bound` of neighbours (a segment of
    one sample: its distance), clipped at 0.
    """
    row = 0
    for i in range(counts.shape[0]):
        low = np.inf if counts[i] > 1 else d[row]
        high = d[row]
        for j in range(row + 1, row + counts[i]):
            low = vmin(low, pair_bound(d[j - 1], d[j], delta[i]))
            high = vmin(high, d[j])
        lower[i] = vmax(low, 0.0)
        upper[i] = high
        row += counts[i]


# ---------------------------------------------------------------------------------------
# Body clearance: a level of the branch and bound over the motion (mpemda_ros.follow's
# _clearance, whose docstring derives the bounds).  A cell is a time block [a, b] of samples
# times a piece [l0, l1] of a link; its corner distances are d00, d10 (sample a, piece ends)
# and d01, d11 (sample b).
# ---------------------------------------------------------------------------------------

#: No sampler refinement below this feed gap (jumps of the motion).
MIN_FEED_GAP = 1e-4


def piece_bound(da, db, length, set_distance):
    """
    Return a lower bound of the distance on a segment with end distances da, db.

    1-Lipschitz: ``(da + db - l) / 2``. Distance to a closed set S (0 inside): ``d(x)^2 =
    |x|^2 + min_{o in S} (|o|^2 - 2 x.o)`` minus ``|x|^2`` is concave (a minimum of affine
    functions), hence along ``x(t) = a + t (b - a)``, ``h(t) = d(x(t))^2 - l^2 t^2`` is
    concave and lies above its chord: ``d(x(t))^2 >= (1 - t) da^2 + t db^2 - l^2 t (1 - t)``,
    a quadratic in t minimized in closed form (second order in l where d is flat); the
    larger of the two bounds. An empty scene gives inf distances: inf - inf is nan there,
    and fmax keeps the Lipschitz bound.
    """
    lip = 0.5 * (da + db - length)
    if not set_distance:
        return lip
    a2, b2, l2 = da * da, db * db, length * length
    t = vmin(vmax((a2 + l2 - b2) / (2.0 * l2), 0.0), 1.0)
    t = select(l2 > 0.0, t, 0.0)
    q = vmax(((b2 - a2 - l2) + l2 * t) * t + a2, 0.0)
    return select((da >= 0.0) & (db >= 0.0), vfmax(lip, np.sqrt(q)), lip)


def cell_bound(d00, d10, d01, d11, frac, la, lb, ta0, tb0, ta1, tb1, ra0, rb0, ra1, rb1,
               span, gap, level, tol, set_distance, sampled):
    """
    Return (bound, split, in_time) of a cell: its lower bound and how it is refined.

    ``frac`` = l1 - l0, ``la``, ``lb`` the link's lengths at a and b; ``t..`` the
    cumulative and ``r..`` the raw travel coordinates of the link's two joints (0, 1) at a
    and b; ``span`` the samples spanned (-1: between two), ``gap`` the feed gap. A cell
    below ``level`` is split, in time when it can and the time loss dominates, else in
    space, while its piece is longer than ``tol`` or the time can still be split.
    """
    ma = piece_bound(d00, d10, frac * la, set_distance)
    mb = piece_bound(d01, d11, frac * lb, set_distance)
    grown = span >= 1
    delta = vmax(select(grown, tb0 - ta0, np.abs(rb0 - ra0)),
                 select(grown, tb1 - ta1, np.abs(rb1 - ra1)))
    bound = vmax(vmax(ma, mb) - delta, 0.5 * (ma + mb - delta))
    piece = frac * vmax(la, lb)
    # Loss of the bound against the corners: in space (per sample) and in time.
    loss_s = vmax(vmin(d00, d10) - ma, vmin(d01, d11) - mb)
    can_time = (span >= 2) & (delta > 0.0)
    if sampled:
        can_time = can_time | ((span <= 1) & (delta > tol) & (gap > MIN_FEED_GAP))
    can_space = (piece > tol) & (can_time | (loss_s > 0.25 * tol))
    split = (bound < level) & (can_time | can_space)
    in_time = can_time & select(can_space, 0.5 * delta > loss_s, True)
    return bound, split, in_time


def clearance_cells(cells, dists, length, cum, raw, feeds, level, tol, set_distance,
                    sampled, mid, code):
    """
    Bound the cells of a level (:func:`cell_bound`) and code how each is refined.

    Returns the least bound of the unsplit cells and of all cells, and the numbers of time
    and of space splits. ``cells`` (4, C) holds ia, ib, link, span (int64), ``dists``
    (6, C) d00, d10, d01, d11, l0, l1; ``length`` (S, N), ``cum``, ``raw`` (S, N + 1),
    ``feeds`` (S,) the samples. Writes each cell's ``code`` (0 kept, 1 split in time, 2 in
    space) and the ``mid`` sample of its time split (ia + span // 2).
    """
    least = math.inf
    least_all = math.inf
    n_time = 0
    n_space = 0
    for c in range(cells.shape[1]):
        ia, ib, lk, span = cells[0, c], cells[1, c], cells[2, c], cells[3, c]
        gap = feeds[ib] - feeds[ia] if sampled else 0.0
        bound, split, in_time = cell_bound(
            dists[0, c], dists[1, c], dists[2, c], dists[3, c], dists[5, c] - dists[4, c],
            length[ia, lk], length[ib, lk], cum[ia, lk], cum[ib, lk], cum[ia, lk + 1],
            cum[ib, lk + 1], raw[ia, lk], raw[ib, lk], raw[ia, lk + 1], raw[ib, lk + 1],
            span, gap, level, tol, set_distance, sampled)
        mid[c] = ia + span // 2
        least_all = vmin(least_all, bound)
        if not split:
            code[c] = 0
            least = vmin(least, bound)
        elif in_time:
            code[c] = 1
            n_time += 1
        else:
            code[c] = 2
            n_space += 1
    return least, least_all, n_time, n_space


def clearance_queries(cells, dists, code, mid, base, vec, n_time, points):
    """
    Write the two new corner points of every split cell to points (2 (T + S'), 3).

    In the order of :func:`clearance_children`: the time splits' (l0, l1) at mid, then the
    space splits' middle lm at a and at b; a point is base + lam vec of its sample's link.
    """
    n_split = points.shape[0] // 2
    t = 0
    s = 2 * n_time
    for c in range(cells.shape[1]):
        if code[c] == 0:
            continue
        lk = cells[2, c]
        if code[c] == 1:
            rows = (mid[c], mid[c])
            lams = (dists[4, c], dists[5, c])
            at = (t, t + n_time)
            t += 1
        else:
            lm = 0.5 * (dists[4, c] + dists[5, c])
            rows = (cells[0, c], cells[1, c])
            lams = (lm, lm)
            at = (s, s + n_split - n_time)
            s += 1
        for k in range(2):
            for i in range(3):
                points[at[k], i] = base[rows[k], lk, i] + lams[k] * vec[rows[k], lk, i]


def clearance_children(cells, dists, code, mid, e, n_time, out_cells, out_dists):
    """
    Write the children of the split cells (2 each), their corners from the new ones ``e``.

    The order of follow's numpy form: the first halves in time, the second halves, then
    the space splits' first and second pieces; a time half of a block spanning fewer than
    two samples spans -1 (between samples, refined by the sampler).
    """
    n_split = e.shape[0] // 2
    n_space = n_split - n_time
    t = 0
    s = 0
    for c in range(cells.shape[1]):
        if code[c] == 0:
            continue
        ia, ib, lk, span = cells[0, c], cells[1, c], cells[2, c], cells[3, c]
        d00, d10, d01, d11 = dists[0, c], dists[1, c], dists[2, c], dists[3, c]
        l0, l1 = dists[4, c], dists[5, c]
        if code[c] == 1:
            e0, e1 = e[t], e[n_time + t]
            half = span // 2 if span >= 2 else -1
            rest = span - span // 2 if span >= 2 else -1
            first, second = t, n_time + t
            t += 1
            out_cells[0, first], out_cells[1, first] = ia, mid[c]
            out_cells[0, second], out_cells[1, second] = mid[c], ib
            out_cells[3, first], out_cells[3, second] = half, rest
            out_dists[0, first], out_dists[1, first] = d00, d10
            out_dists[2, first], out_dists[3, first] = e0, e1
            out_dists[0, second], out_dists[1, second] = e0, e1
            out_dists[2, second], out_dists[3, second] = d01, d11
            out_dists[4, first], out_dists[5, first] = l0, l1
            out_dists[4, second], out_dists[5, second] = l0, l1
        else:
            ea, eb = e[2 * n_time + s], e[2 * n_time + n_space + s]
            lm = 0.5 * (l0 + l1)
            first, second = 2 * n_time + s, 2 * n_time + n_space + s
            s += 1
            out_cells[0, first], out_cells[1, first] = ia, ib
            out_cells[0, second], out_cells[1, second] = ia, ib
            out_cells[3, first], out_cells[3, second] = span, span
            out_dists[0, first], out_dists[1, first] = d00, ea
            out_dists[2, first], out_dists[3, first] = d01, eb
            out_dists[0, second], out_dists[1, second] = ea, d10
            out_dists[2, second], out_dists[3, second] = eb, d11
            out_dists[4, first], out_dists[5, first] = l0, lm
            out_dists[4, second], out_dists[5, second] = lm, l1
        out_cells[2, first], out_cells[2, second] = lk, lk


# ---------------------------------------------------------------------------------------
# The row rules of the cap search (mpemda_ros.planners.mpemda.search): array functions over
# a stack of R rows (caps) of M candidates.  They are written once, in numpy: element-wise
# arithmetic and comparisons (numba compiles them into loops of the same operations), and
# the helpers below for what goes across a row (a reduction, a pick, a choice of rows) or
# broadcasts over four axes.  Here the helpers are numpy calls; compiled (and in the Python
# run) they are the loops ``_loop_*`` of the same semantics, which numba compiles in a
# fraction of the time its generic array functions take (np.where, 4-axis broadcasting).
# ---------------------------------------------------------------------------------------

#: Samples of a segment from the current point to a candidate (the end included).
SEGMENT_SAMPLES = 8
_SEGMENT_T = np.arange(1, SEGMENT_SAMPLES + 1) / SEGMENT_SAMPLES


def column(values):
    """Return values (R,) reshaped to (R, 1), to broadcast over the rows' candidates."""
    return values.reshape(-1, 1)


def lerp(a, b, t):
    """Return the point a + t (b - a) of the segment a -> b."""
    return a + t * (b - a)


def row_any(a):
    """Return whether each row of a (R, M) bool array has a True: a.any(axis=1)."""
    return a.any(axis=1)


def row_argmin(a):
    """Return the first index of each row's minimum (a NaN's, if any): a.argmin(axis=1)."""
    return a.argmin(axis=1)


def row_pick(a, index):
    """Return a[r, index[r]] of every row r of a (R, M) or (R, M, 3) array."""
    return a[np.arange(len(index)), index]


def rows_where(condition, a, b):
    """Return the rows of a where condition (R,) holds, else those of b: (R,) or (R, 3)."""
    return np.where(condition.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)


def where_inf(condition, a):
    """Return a where condition holds, else inf: np.where(condition, a, inf), (R, M)."""
    return np.where(condition, a, np.inf)


def samples_clear(d, start, count, clearance):
    """
    Return (R, K) masks: whether the ``count`` samples of a segment all keep the clearance.

    ``d[:, start:]`` (R, K * count) are the distances of the samples of K segments per row,
    segment by segment.
    """
    return (d[:, start:].reshape(d.shape[0], -1, count) > clearance).all(axis=2)


def segment_samples(origins, ends):
    """
    Return the SEGMENT_SAMPLES points (J, S, K, 3) of segments origins[j] -> ends[j, s].

    The samples are at t = 1/K, ..., 1 (:func:`lerp`; the end point included, the origin
    not).
    """
    return lerp(origins[:, None, None, :], ends[:, :, None, :], _SEGMENT_T[:, None])


def _loop_row_any(a):
    out = np.zeros(a.shape[0], np.bool_)
    for r in range(a.shape[0]):
        for j in range(a.shape[1]):
            if a[r, j]:
                out[r] = True
                break
    return out


def _loop_row_argmin(a):
    out = np.zeros(a.shape[0], np.int64)
    for r in range(a.shape[0]):
        best, low = 0, a[r, 0]
        if low == low:
            for j in range(1, a.shape[1]):
                value = a[r, j]
                if value != value:          # the first NaN, as np.argmin
                    best = j
                    break
                if value < low:
                    best, low = j, value
        out[r] = best
    return out


def _loop_row_pick(a, index):
    out = np.empty_like(a[:, 0])
    for r in range(index.shape[0]):
        out[r] = a[r, index[r]]
    return out


def _loop_rows_where(condition, a, b):
    out = b.copy()
    for r in range(condition.shape[0]):
        if condition[r]:
            out[r] = a[r]
    return out


def _loop_where_inf(condition, a):
    out = np.empty_like(a)
    for r in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[r, j] = a[r, j] if condition[r, j] else math.inf
    return out


def _loop_samples_clear(d, start, count, clearance):
    segments = (d.shape[1] - start) // count
    out = np.ones((d.shape[0], segments), np.bool_)
    for r in range(d.shape[0]):
        for k in range(segments):
            for s in range(count):
                if not d[r, start + k * count + s] > clearance:
                    out[r, k] = False
                    break
    return out


def _loop_segment_samples(origins, ends):
    out = np.empty((ends.shape[0], ends.shape[1], SEGMENT_SAMPLES, 3))
    for j in range(ends.shape[0]):
        for s in range(ends.shape[1]):
            for k in range(SEGMENT_SAMPLES):
                for c in range(3):
                    out[j, s, k, c] = lerp(origins[j, c], ends[j, s, c], _SEGMENT_T[k])
    return out


def cap_points(origin, dirs, length):
    """Return the points origin[r] + length[r] * dirs[r, m] (R, M, 3) of a cap stack."""
    return origin.reshape(-1, 1, 3) + dirs * length.reshape(-1, 1, 1)


def cap_grid_choice(points, dirs, energy, d_obs, free):
    """
    Return the grid choice of every row: the free candidate of least E (any, if none).

    Returns (any free (R,), the masked E (R, M): inf where not eligible, the index (R,),
    and the chosen point, direction, E, d_obs and free).
    """
    any_free = row_any(free)
    masked = where_inf(free | ~column(any_free), energy)
    best = row_argmin(masked)
    return (any_free, masked, best, row_pick(points, best), row_pick(dirs, best),
            row_pick(energy, best), row_pick(d_obs, best), row_pick(free, best))


def cap_patch(origin, axis, length, pdirs, cos_limit, grid_point, speculate):
    """
    Return the refinement patch of every row: (inside the cap (R, P), points, request).

    ``pdirs`` (R, P, 3) are the patch directions about the grid choice; a direction is
    inside the cap when its cosine to the unit axis is at least ``cos_limit`` (less 1e-12:
    the grid's own boundary directions). The request is the points to evaluate: the patch
    points, followed (``speculate``) by the SEGMENT_SAMPLES samples of the segments from
    the origin to every patch point and to the grid choice, segment by segment.
    """
    ax, ay, az = axis[:, 0], axis[:, 1], axis[:, 2]
    norm = np.sqrt(dot3(ax, ay, az, ax, ay, az))
    ux, uy, uz = column(ax / norm), column(ay / norm), column(az / norm)
    # The order of np.einsum('jmk,jk->jm'), the reference's, to the bit.
    cosine = einsum_dot3(pdirs[:, :, 0], pdirs[:, :, 1], pdirs[:, :, 2], ux, uy, uz)
    inside = cosine >= column(cos_limit) - 1e-12
    ppoints = cap_points(origin, pdirs, length)
    if not speculate:
        return inside, ppoints, ppoints
    ends = np.concatenate((ppoints, grid_point.reshape(-1, 1, 3)), axis=1)
    samples = segment_samples(origin, ends)
    return inside, ppoints, np.concatenate(
        (ppoints, samples.reshape(origin.shape[0], -1, 3)), axis=1)


def cap_refine(inside, ppoints, pdirs, penergy, pd_obs, npatch, clearance, grid_point,
               grid_dir, grid_energy, grid_d_obs, grid_free):
    """
    Return the refined choice of every row: the patch point of least E that is better.

    A patch point is taken when it is inside the cap, keeps the clearance (unless the grid
    choice does not either) and has a lower E than the grid choice. ``penergy`` and
    ``pd_obs`` (R, >= npatch) hold the patch's E and d_obs in their first ``npatch``
    columns. Returns (refined (R,), index (R,), point, direction, E, d_obs).
    """
    energy, dist = penergy[:, :npatch], pd_obs[:, :npatch]
    ok = inside & ((dist > clearance) | ~column(grid_free)) & (energy < column(grid_energy))
    refined = row_any(ok)
    best = row_argmin(where_inf(ok, energy))
    return (refined, best,
            rows_where(refined, row_pick(ppoints, best), grid_point),
            rows_where(refined, row_pick(pdirs, best), grid_dir),
            rows_where(refined, row_pick(energy, best), grid_energy),
            rows_where(refined, row_pick(dist, best), grid_d_obs))


def cap_checked(any_free, clear_refined, clear_grid, point, direction, energy, d_obs, free,
                grid_point, grid_dir, grid_energy, grid_d_obs):
    """
    Return the choice after the segment checks, and the rows left for the fallback.

    Rows with a free candidate whose refined choice's segment is blocked take the grid
    choice if its segment is clear; if it is blocked too, they are the fallback's rows.
    """
    grid_only = any_free & ~clear_refined & clear_grid
    return (rows_where(grid_only, grid_point, point),
            rows_where(grid_only, grid_dir, direction),
            rows_where(grid_only, grid_energy, energy),
            rows_where(grid_only, grid_d_obs, d_obs),
            free | grid_only,
            any_free & ~clear_refined & ~clear_grid)


def cap_speculated(inside, ppoints, pdirs, penergy, pd_obs, npatch, clearance, any_free,
                   grid_point, grid_dir, grid_energy, grid_d_obs, grid_free):
    """
    Return :func:`cap_checked` of :func:`cap_refine`, the segments' samples in the request.

    ``pd_obs[:, npatch:]`` are the distances of the samples of :func:`cap_patch`'s
    speculative request: the segments to every patch point, then to the grid choice.
    """
    refined, best, point, direction, energy, d_obs = cap_refine(
        inside, ppoints, pdirs, penergy, pd_obs, npatch, clearance, grid_point, grid_dir,
        grid_energy, grid_d_obs, grid_free)
    clear = samples_clear(pd_obs, npatch, SEGMENT_SAMPLES, clearance)
    pick = rows_where(refined, best, np.full_like(best, npatch))
    # (A C-contiguous copy of the column: the one signature of cap_checked.)
    return cap_checked(any_free, row_pick(clear, pick), clear[:, npatch].copy(), point,
                       direction, energy, d_obs, grid_free, grid_point, grid_dir,
                       grid_energy, grid_d_obs)


# ---------------------------------------------------------------------------------------
# The search of one cap of a walk run alone (mpemda_ros.planners.mpemda.search's
# search_alone_steps): search_caps_steps's rules and its two field requests in one call.
# The rotations and the scene's product are the same BLAS products as numpy's (numba calls
# BLAS for ``@`` and ``np.dot``), so the choice is the same to the bit (test_cap_search).
# ---------------------------------------------------------------------------------------

def turned(local, axis):
    """
    Return the directions local (M, 3) about +Z turned onto axis (1, 3), and the error.

    ``selection.rotate_local`` of one axis: ``local @ frame.T`` with the frame of
    :func:`cap_frames`; the error counts an invalid axis (its directions are garbage).
    """
    frame = np.empty((1, 3, 3))
    bad = cap_frames(axis, frame)
    return local @ frame[0].T, bad


def scene_product(points, wt):
    """Return the scene's product (R, m) of points (m, 3): ``Scene``'s ``_product``."""
    hp = np.empty((points.shape[0], 4))
    homogeneous(points, hp)
    return np.dot(wt, hp.T)


def scene_field(points, wt, index, params, targets, squared, continuous, cap):
    """
    Return E and d_obs of points (M, 3): ``Scene.field`` of a plain scene in one chunk.

    The scene's product (``wt`` (R, 4) times the homogeneous points) and
    :func:`field_energy` with the scene's packed primitives (``index``, ``params``).
    """
    energy, d_obs = np.empty(points.shape[0]), np.empty(points.shape[0])
    field_energy(scene_product(points, wt), index, params, points, targets, squared,
                 continuous, cap, energy, d_obs)
    return energy, d_obs


def search_alone(clearance, origin, axis, length, local, patch, cos_limit, wt, index, params,
                 targets, squared, continuous, cap):
    """
    Return the search of one cap without preference, its requests answered.

    The steps of ``search_caps_steps`` for J = 1: the grid (its field), the grid choice,
    the refinement patch (its field), the refined choice, and the segment checks of the
    refined and the grid choice (their distances; the speculative search's samples give
    the same choice). Returns the choice as one row (point, direction, E, d_obs, free as
    1.0 or 0.0) and whether it is final: not when the fallback is needed or an axis is
    invalid (then the caller runs ``search_caps_steps``).
    """
    dirs, bad = turned(local[0], axis)
    dirs = dirs.reshape(1, -1, 3)
    points = cap_points(origin, dirs, length)
    energy, d_obs = scene_field(points.reshape(-1, 3), wt, index, params, targets, squared,
                                continuous, cap)
    energy, d_obs = energy.reshape(1, -1), d_obs.reshape(1, -1)
    any_free, _, _, grid_point, grid_dir, grid_energy, grid_d_obs, grid_free = \
        cap_grid_choice(points, dirs, energy, d_obs, d_obs > clearance)
    pdirs, bad_patch = turned(patch[0], grid_dir)
    pdirs = pdirs.reshape(1, -1, 3)
    # (Every call below takes the types of its calls from Python, so that it compiles no
    # second signature: a run-time False, the C copies of the columns.)
    inside, ppoints, _ = cap_patch(origin, axis, length, pdirs, cos_limit, grid_point,
                                   bad < 0)
    penergy, pd_obs = scene_field(ppoints.reshape(-1, 3), wt, index, params, targets,
                                  squared, continuous, cap)
    _, _, point, direction, chosen_energy, chosen_d_obs = cap_refine(
        inside, ppoints, pdirs, penergy.reshape(1, -1), pd_obs.reshape(1, -1),
        ppoints.shape[1], clearance, grid_point, grid_dir, grid_energy, grid_d_obs, grid_free)
    clear = np.ones((1, 2), np.bool_)
    if any_free[0]:
        ends = np.concatenate((point.reshape(1, 1, 3), grid_point.reshape(1, 1, 3)), axis=1)
        samples = segment_samples(origin, ends).reshape(-1, 3)
        distance = np.empty(samples.shape[0])
        chunk_distance(scene_product(samples, wt), index, params, distance)
        clear = samples_clear(distance.reshape(1, -1), 0, SEGMENT_SAMPLES, clearance)
    point, direction, chosen_energy, chosen_d_obs, free, fallback = cap_checked(
        any_free, clear[:, 0].copy(), clear[:, 1].copy(), point, direction, chosen_energy,
        chosen_d_obs, grid_free, grid_point, grid_dir, grid_energy, grid_d_obs)
    row = np.empty(9)
    row[0:3], row[3:6] = point[0], direction[0]
    row[6], row[7], row[8] = chosen_energy[0], chosen_d_obs[0], 1.0 if free[0] else 0.0
    return row, bad + bad_patch == 0 and not fallback[0]


# ---------------------------------------------------------------------------------------
# The follow-the-leader motion (mpemda_ros.follow): the whole chain of a feed sample and
# the frames of Eq. 1.  The element rules below are what follow's numpy path evaluates on
# (F,) arrays, one link at a time; the loops compile them for every sample and link in
# one call.  The helpers search_left and unit_hypot are numpy calls there and scalar code
# of the same semantics here.
# ---------------------------------------------------------------------------------------

def search_left(sorted_values, v):
    """Return the first index i with sorted_values[i] >= v (NaN sorts last): searchsorted."""
    return sorted_values.searchsorted(v, side='left')


def unit_hypot(a, b):
    """
    Return ``hypot(a, b)`` of unit-vector components (same shape), to 1 ulp.

    ``sqrt(a^2 + b^2)`` (np.hypot is several times slower); np.hypot where the squares
    could underflow (never in practice, but alpha is taken from a / rho, b / rho).
    """
    out = np.sqrt(a * a + b * b)
    tiny = np.flatnonzero(out < 1e-140)
    if tiny.size:
        out[tiny] = np.hypot(a[tiny], b[tiny])
    return out


def _scalar_search_left(sorted_values, v):
    lo, hi = 0, sorted_values.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        a = sorted_values[mid]
        if a < v or (v != v and a == a):    # numpy's order: NaN after every number
            lo = mid + 1
        else:
            hi = mid
    return lo


def _scalar_unit_hypot(a, b):
    out = np.sqrt(a * a + b * b)
    return np.hypot(a, b) if out < 1e-140 else out


def frame_cos_sin(ux, uy, rho):
    """
    Return cos alpha, sin alpha = u_x / rho, u_y / rho of a link axis u in frame i-1.

    alpha = 0 (1, 0) where rho = hypot(u_x, u_y) vanishes (theta = +-90 deg, Eq. 1).
    """
    inv = 1.0 / rho
    defined = rho > 1e-300
    return select(defined, ux * inv, 1.0), select(defined, uy * inv, 0.0)


def frame_axes(xk, yk, zk, ca, sa, rho, uz):
    """
    Return component k of the axes y_i, z_i of R_i = R_{i-1} Rz(alpha) Ry(theta) (Eq. 1).

    ``y_i = -sin a x + cos a y`` and ``z_i = sin t (cos a x + sin a y) + cos t z`` with
    cos t = rho, sin t = -u_z, from component k of the axes x, y, z of R_{i-1}.
    """
    xa = ca * xk + sa * yk
    return yk * ca - sa * xk, zk * rho - uz * xa


def link_vector(joints, f, i):
    """Return link i + 1's vector of sample f of joints (F, N+1, 3) and its length."""
    d0 = joints[f, i + 1, 0] - joints[f, i, 0]
    d1 = joints[f, i + 1, 1] - joints[f, i, 1]
    d2 = joints[f, i + 1, 2] - joints[f, i, 2]
    return d0, d1, d2, np.sqrt(einsum_dot3(d0, d1, d2, d0, d1, d2))


def peak_key(joints, out):
    """
    Fill ``out`` (F,) with minus the smallest cos psi_i of every sample of joints (F, N+1, 3).

    The loop form of follow's peak key: the unit link axes (norms and cosines summed as
    np.einsum does, :func:`einsum_dot3`), link 1 against +X, each further link against the
    one before; a NaN propagates as in np.min.
    """
    for f in range(joints.shape[0]):
        p0, p1, p2, low = 0.0, 0.0, 0.0, 0.0
        for i in range(joints.shape[1] - 1):
            d0, d1, d2, norm = link_vector(joints, f, i)
            d0, d1, d2 = d0 / norm, d1 / norm, d2 / norm
            if i == 0:
                low = d0
            else:
                low = vmin(low, einsum_dot3(d0, d1, d2, p0, p1, p2))
            p0, p1, p2 = d0, d1, d2
        out[f] = -low


def link_cosines(joints, lengths, cosines):
    """
    Fill ``lengths`` and ``cosines`` (F, N) with |l_i| and cos psi_i of joints (F, N+1, 3).

    The loop form of the invariant check's deflections (mpemda_ros.invariants), from the
    link vectors l_i alone: link 1 against +X, each further link against the one before,
    summed as np.einsum does (:func:`einsum_dot3`); NaN where a link has no length.
    """
    for f in range(joints.shape[0]):
        p0, p1, p2, p_len = 0.0, 0.0, 0.0, 0.0
        for i in range(joints.shape[1] - 1):
            d0, d1, d2, length = link_vector(joints, f, i)
            lengths[f, i] = length
            safe = select(length > 0.0, length, math.nan)
            if i == 0:
                cosines[f, i] = d0 / safe
            else:
                cosines[f, i] = einsum_dot3(d0, d1, d2, p0, p1, p2) / (safe * p_len)
            p0, p1, p2, p_len = d0, d1, d2, safe


def motion_frames(joints, out):
    """
    Return whether every link has a length; fill ``out`` (4, F, N) with u_x, u_y, u_z, rho.

    The loop form of follow's frames: for every sample of ``joints`` (F, N+1, 3), the unit
    axis d_i of each link in frame i-1 (``u = R_{i-1}^T d_i``, u_x of link 1 its x
    component) and rho = hypot(u_x, u_y), the frame carried by :func:`frame_cos_sin` and
    :func:`frame_axes`. Stops at a link of length <= 0 (False).
    """
    for f in range(joints.shape[0]):
        x0, x1, x2 = 1.0, 0.0, 0.0                    # R_0 = I
        y0, y1, y2 = 0.0, 1.0, 0.0
        z0, z1, z2 = 0.0, 0.0, 1.0
        for i in range(out.shape[2]):
            d0 = joints[f, i + 1, 0] - joints[f, i, 0]
            d1 = joints[f, i + 1, 1] - joints[f, i, 1]
            d2 = joints[f, i + 1, 2] - joints[f, i, 2]
            norm = np.sqrt(dot3(d0, d1, d2, d0, d1, d2))
            if norm <= 0:
                return False
            d0, d1, d2 = d0 / norm, d1 / norm, d2 / norm
            ux = d0 if i == 0 else dot3(d0, d1, d2, x0, x1, x2)
            uy = dot3(y0, y1, y2, d0, d1, d2)
            uz = dot3(z0, z1, z2, d0, d1, d2)
            rho = unit_hypot(ux, uy)
            ca, sa = frame_cos_sin(ux, uy, rho)
            y0, z0 = frame_axes(x0, y0, z0, ca, sa, rho, uz)
            y1, z1 = frame_axes(x1, y1, z1, ca, sa, rho, uz)
            y2, z2 = frame_axes(x2, y2, z2, ca, sa, rho, uz)
            x0, x1, x2 = d0, d1, d2
            out[0, f, i], out[1, f, i], out[2, f, i], out[3, f, i] = ux, uy, uz, rho
    return True


def follow_chain(m, x, y, z, verts, seg, cum, skip, l2, params, joints, out):
    """
    Fill joints 1..N of ``params`` (F, N+1) and ``joints`` (F, N+1, 3): the path's chain.

    The loop form of follow's chain beyond joint 0 (x, y, z (F,), its first vertices
    ``m``): per link one :func:`follow_step` of every sample (``out`` (4, F) its result),
    then the first vertex at least ``skip`` of arc length (``cum``) beyond the new joint.
    ``m``, x, y and z are overwritten.
    """
    for i in range(1, params.shape[1]):
        follow_step(m, x, y, z, verts, seg, l2, out)
        for j in range(m.shape[0]):
            params[j, i] = out[0, j]
            x[j] = joints[j, i, 0] = out[1, j]
            y[j] = joints[j, i, 1] = out[2, j]
            z[j] = joints[j, i, 2] = out[3, j]
            m[j] = search_left(cum, out[0, j] + skip)


# ---------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------

#: The element functions, in dependency order, and the compiled entry points.
_ELEMENT = ('dot3', 'einsum_dot3', 'radius', 'slab', 'sphere', 'cuboid', 'cylinder', 'cone',
            'incomplete_cylinder', 'inside_ball', 'chord_root', 'cap_frame', 'potential', 'aim',
            'energy', 'piece_bound', 'cell_bound', 'column', 'lerp', 'next_joint', 'chord_angle',
            'deflection', 'sphere_crossing', 'path_point', 'follow_on_path', 'pair_bound',
            'turned', 'scene_product', 'scene_field', 'bisect_right', 'bisect_left',
            'frame_cos_sin', 'frame_axes', 'link_vector')
_ENTRY = ('homogeneous', 'chunk_distance', 'segment_points', 'segment_bounds', 'follow_step',
          'chain_params', 'chain_back', 'chord_deflections', 'chord_preimages', 'cap_frames',
          'energies', 'field_energy', 'clearance_cells', 'clearance_queries',
          'clearance_children', 'cap_points', 'cap_grid_choice', 'cap_patch', 'cap_refine',
          'cap_checked', 'cap_speculated', 'search_alone', 'motion_frames', 'follow_chain',
          'peak_key', 'link_cosines')
#: The helpers' forms on scalars and loops (compiled, and the Python run).
_SCALAR_HELPERS = {'vmax': _scalar_max, 'vmin': _scalar_min, 'vfmax': _scalar_fmax,
                   'select': _scalar_select, 'row_any': _loop_row_any,
                   'row_argmin': _loop_row_argmin, 'row_pick': _loop_row_pick,
                   'rows_where': _loop_rows_where, 'where_inf': _loop_where_inf,
                   'samples_clear': _loop_samples_clear,
                   'segment_samples': _loop_segment_samples,
                   'search_left': _scalar_search_left, 'unit_hypot': _scalar_unit_hypot}


def _warm_up(ns: Any) -> None:
    """Call every entry point once with the argument types of its callers (compile/load)."""
    for kind in range(6):
        ns.chunk_distance(np.zeros((3, 2)), np.array([[kind, 0, 1, 2]], np.int64),
                          np.ones((1, 4)), np.empty(2))
    ns.homogeneous(np.zeros((2, 3)), np.empty((2, 4)))
    count = np.ones(1, np.int64)
    ns.segment_points(np.zeros((1, 3)), np.ones((1, 3)), count, np.empty((1, 3)))
    ns.segment_bounds(np.zeros(1), count, np.zeros(1), np.empty(1), np.empty(1))
    ns.follow_step(np.zeros(1, np.int64), np.zeros(1), np.zeros(1), np.zeros(1),
                   np.ones((3, 1)), np.ones((8, 1)), 0.5, np.empty((4, 1)))
    one, marks, cum, verts, seg = np.zeros(1), np.zeros(0), np.array([0.0, 9.0]), \
        np.array([[0.0, 9.0], [0.0, 0.0], [0.0, 0.0]]), np.array([[0.0], [0.0], [0.0],
                                                                 [1.0], [0.0], [0.0],
                                                                 [9.0], [0.0]])
    ns.chord_deflections(one, np.ones(1, np.bool_), 1.0, marks, cum, 1.0, verts, seg, 1.0,
                         np.empty((9, 1)))
    ns.chord_preimages(one, 1, marks, cum, 1.0, verts, seg, 1.0, 1e-9, np.empty(2))
    rows = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [9.0, 0.0, 0.0]])
    ns.chain_params(1.0, 1.0, 1.0, 0.0, 0.5, rows, rows[1:], np.ones(2), np.arange(3.0),
                    np.empty(2))
    ns.chain_back(2.0, 1, 1.0, rows, rows[1:], np.arange(3.0))
    ns.cap_frames(np.ones((1, 3)), np.empty((1, 3, 3)))
    for squared in (False, True):
        for continuous in (False, True):
            ns.field_energy(np.zeros((3, 2)), np.array([[0, 0, 1, 2]], np.int64),
                            np.ones((1, 4)), np.zeros((2, 3)), np.zeros((1, 3)), squared,
                            continuous, 1e3, np.empty(2), np.empty(2))
            ns.energies(np.zeros((2, 3)), np.zeros((1, 3)), np.zeros(2), squared,
                        continuous, 1e3, np.empty(2))
    cells, dists = np.array([[0], [1], [0], [1]], np.int64), np.ones((6, 1))
    mid, code = np.zeros(1, np.int64), np.ones(1, np.int64)
    for flag in (False, True):
        ns.clearance_cells(cells, dists, np.ones((2, 1)), np.ones((2, 2)), np.ones((2, 2)),
                           np.ones(2), 1.0, 0.01, flag, flag, mid, code)
    ns.clearance_queries(cells, dists, code, mid, np.ones((2, 1, 3)), np.ones((2, 1, 3)), 1,
                         np.empty((2, 3)))
    ns.clearance_children(cells, dists, code, mid, np.ones(2), 1, np.empty((4, 2), np.int64),
                          np.empty((6, 2)))
    # The cap search's row rules, with the C-contiguous arrays of its callers.
    row, dirs, vec = np.ones((1, 3)), np.ones((1, 2, 3)), np.ones(1)
    grid, mask, flag = np.ones((1, 2)), np.ones((1, 2), np.bool_), np.ones(1, np.bool_)
    ns.cap_points(row, dirs, vec)
    ns.cap_grid_choice(dirs, dirs, grid, grid, mask)
    for speculate in (False, True):
        ns.cap_patch(row, row, vec, dirs, vec, row, speculate)
    ns.cap_refine(mask, dirs, dirs, grid, grid, 2, 0.5, row, row, vec, vec, flag)
    ns.cap_checked(flag, flag, flag, row, row, vec, vec, flag, row, row, vec, vec)
    request = np.ones((1, 2 + 3 * SEGMENT_SAMPLES))
    ns.cap_speculated(mask, dirs, dirs, request, request, 2, 0.5, flag, row, row, vec, vec,
                      flag)
    for squared in (False, True):
        for continuous in (False, True):
            ns.search_alone(0.5, row, row, vec, dirs, dirs, vec, np.ones((1, 4)),
                            np.array([[0, 0, 1, 2]], np.int64), np.ones((1, 4)), row, squared,
                            continuous, 1e3)
    ns.motion_frames(np.ones((1, 2, 3)), np.empty((4, 1, 1)))
    ns.peak_key(np.ones((1, 2, 3)), np.empty(1))
    ns.link_cosines(np.ones((1, 2, 3)), np.empty((1, 1)), np.empty((1, 1)))
    ns.follow_chain(np.zeros(1, np.int64), np.zeros(1), np.zeros(1), np.zeros(1),
                    np.ones((3, 1)), np.ones((8, 1)), np.zeros(2), 0.5, 0.5, np.empty((1, 2)),
                    np.empty((1, 2, 3)), np.empty((4, 1)))


def _rebound(names, helpers: Dict[str, Any], wrap) -> types.SimpleNamespace:
    """
    Return the functions ``names`` of this module bound to ``helpers``, each wrapped.

    ``helpers`` maps a helper's name to its scalar or loop form, bound like the rest (a
    loop may call an element function).
    """
    space = dict(globals())
    out = {}

    def bind(name: str, fn: Any) -> Any:
        copy = types.FunctionType(fn.__code__, space, name, fn.__defaults__)
        copy.__qualname__, copy.__module__, copy.__doc__ = fn.__qualname__, __name__, fn.__doc__
        return wrap(copy)

    for name, fn in helpers.items():
        space[name] = bind(name, fn)
    for name in _ELEMENT + _ENTRY:
        space[name] = out[name] = bind(name, globals()[name])
    return types.SimpleNamespace(**{name: out[name] for name in names})


def python_functions() -> types.SimpleNamespace:
    """Return the compiled functions as plain Python (scalar helpers): the reference run."""
    return _rebound(_ENTRY, _SCALAR_HELPERS, lambda fn: fn)


def _cache_ready(numba: Any) -> bool:
    """Make numba's cache usable (see the module doc); return False when there is none."""
    try:
        numba.njit(cache=True)(_scalar_select)
        return True
    except RuntimeError:        # no writable folder beside the source or in the user cache
        pass
    # Imported here for start-up time (tempfile pulls in shutil and random).
    import tempfile
    user = os.getuid() if hasattr(os, 'getuid') else os.environ.get('USERNAME', 'user')
    folder = os.path.join(tempfile.gettempdir(), 'mpemda_ros-numba-%s' % user)
    try:
        os.makedirs(folder, exist_ok=True)
        numba.config.CACHE_DIR = folder
        numba.njit(cache=True)(_scalar_select)
        return True
    except (OSError, RuntimeError):
        numba.config.CACHE_DIR = ''
        return False


def _build() -> types.SimpleNamespace:
    # Imported here: numba is optional and costs ~0.4 s to import (start-up time).
    import numba
    if numba.config.DISABLE_JIT:
        _set_status('python', 'NUMBA_DISABLE_JIT is set: the compiled functions run as Python')
        return python_functions()
    cache = _cache_ready(numba)
    if not cache:
        _warn('no writable numba cache folder (beside the package, in the user '
              'cache, NUMBA_CACHE_DIR or the temp dir): the compiled kernels are '
              'compiled in every process')
    options = {'cache': cache, 'nogil': False, 'error_model': 'numpy'}
    # The helpers and element functions are inlined into the loops (numba IR inlining):
    # a call per element would cost as much as the arithmetic.
    inline = dict(options, inline='always')

    # No call releases the GIL (nogil False): they take microseconds to a few
    # milliseconds, and a released GIL had to be won back after every call from the
    # threads that took it meanwhile (a spinning executor keeps it up to the 5 ms switch
    # interval): a plan beside a busy executor stalled for seconds.
    ns = _rebound(_ENTRY, _SCALAR_HELPERS, lambda fn: numba.njit(
        **(options if fn.__name__ in _ENTRY else inline))(fn))
    _warm_up(ns)
    _set_status('compiled', 'numba %s%s' % (numba.__version__,
                                            '' if cache else ', no cache folder'))
    return ns


#: The background loading starts this long after the first call (module doc).
LOAD_DELAY_S = 1.0

_lock = threading.Lock()
_wake = threading.Event()
_state: Dict[str, Any] = {'impl': None, 'status': 'not loaded', 'detail': '',
                          'thread': None, 'done': False, 'suspended': 0}


def _set_status(status: str, detail: str) -> None:
    _state['status'], _state['detail'] = status, detail


def _load_now() -> None:
    try:
        impl: Optional[types.SimpleNamespace] = _build()
    except Exception as exc:    # noqa: B902  (any failure leaves the numpy path)
        impl = None
        _set_status('off', '%s: %s' % (type(exc).__name__, exc))
        _warn('compiled kernels unavailable (%s): using the numpy path', _state['detail'])
    with _lock:
        _state['impl'] = impl
        _state['done'] = True


def mode() -> str:
    """Return the loading mode of :data:`MODE_ENV`: 'auto' (also when unset), 'wait' or 'off'."""
    value = os.environ.get(MODE_ENV, 'auto').strip().lower()
    return value if value in ('auto', 'wait', 'off') else 'auto'


def compiled() -> Optional[types.SimpleNamespace]:
    """
    Return the compiled functions, or None while (or when) the numpy path serves.

    The first call starts loading them (module doc); the calls are cheap after that.
    """
    if _state['suspended']:
        return None
    impl = _state['impl']
    if impl is not None or _state['done']:
        return impl
    how = mode()
    if how == 'off':
        with _lock:
            if not _state['done']:
                _set_status('off', '%s=off' % MODE_ENV)
                _state['done'] = True
        return None
    if how == 'wait':
        return load()
    with _lock:
        if _state['thread'] is None:
            _state['thread'] = threading.Thread(target=_load_later, name='mpemda-kernels',
                                                daemon=True)
            _state['thread'].start()
    return _state['impl']


def _load_later() -> None:
    # Sleeping holds no GIL: the first plans run undisturbed, and a process that ends
    # within the delay (one CLI plan) never imports numba.
    if not _wake.wait(LOAD_DELAY_S):
        _fill_cache_in_child()
    _load_now()


def _fill_cache_in_child() -> None:
    """
    Compile into numba's cache in a child process, so that this one only loads it.

    Compiling takes tens of seconds of Python on a cold cache, and it holds the GIL:
    beside it a node's worker and stream guard would run at a fraction of their speed. A
    child has its own interpreter; waiting for it holds no GIL, and loading a warm cache
    here takes under a second. Without a cache folder the child's work is lost and this
    process compiles as before; any failure of the child leaves the loading here to say
    what is wrong.
    """
    # Imported here: start-up time (the module is imported by every plan).
    import subprocess
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    paths = [root] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths), **{MODE_ENV: 'wait'})
    try:
        subprocess.run([sys.executable, '-c', 'from mpemda_ros import kernels; kernels.load()'],
                       env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=CHILD_TIMEOUT_S, check=False)
    except (OSError, subprocess.SubprocessError):
        pass


#: How long the background loading waits for the child that fills the cache.
CHILD_TIMEOUT_S = 600.0


def load() -> Optional[types.SimpleNamespace]:
    """Load the compiled functions now (or wait for the loading thread); return them."""
    with _lock:
        thread = _state['thread']
        if thread is None and not _state['done']:
            thread = _state['thread'] = threading.current_thread()
            own = True
        else:
            own = False
    if own:
        _load_now()
    elif thread is not None and thread is not threading.current_thread():
        _wake.set()
        thread.join()
    return _state['impl']


@contextlib.contextmanager
def numpy_path() -> Iterator[None]:
    """Run the numpy path inside the block, in every thread (comparisons, benchmarks)."""
    with _lock:
        _state['suspended'] += 1
    try:
        yield
    finally:
        with _lock:
            _state['suspended'] -= 1


def c_array(values: Any) -> np.ndarray:
    """
    Return ``values`` as the compiled calls take arrays: C-contiguous, aligned, writable.

    float64; the array itself when it is one already, else a copy. A call with another
    layout (a view, a read-only or unaligned buffer) would make numba compile a new
    signature at run time, for seconds, beside the plan.
    """
    if isinstance(values, np.ndarray) and values.dtype == np.float64:
        flags = values.flags
        if flags.c_contiguous and flags.aligned and flags.writeable:
            return values
    return np.array(values, np.float64, order='C')


def rules() -> Any:
    """Return the compiled functions once loaded (:func:`compiled`), else this module."""
    impl = compiled()
    return _MODULE if impl is None else impl


def status() -> Tuple[str, str]:
    """Return (state, detail): 'compiled', 'python', 'off' or 'not loaded', and why."""
    return _state['status'], _state['detail']
