"""
Selection ranges of MPE-MDA: small-link lengths and angles (Eq. 9-17, Table 3).

One link of length L is replaced by n virtual small links of length l_n (Fig. 7). When the
link deflects by at most psi_max, each small link turns by at most gamma_n against the
previous one, and the first small link makes at most beta_n with the link itself:

* Eq. 10-11: 2 beta_n + (n - 1)(180 - gamma_n) = 180 (n - 1) and 2 beta_n + gamma_n = psi_max,
  hence beta_n = (n - 1) gamma_n / 2 and gamma_n = psi_max / n (Table 3);
* Eq. 12 (odd n) and Eq. 13 (even n): projecting the small links on the link gives l_n;
  Eq. 13 as printed lacks the factor 2 in front of its sum (paper_notes.md, point 2): with
  it, both reduce to Eq. 14, l_n = L sin(psi_max / 2n) / sin(psi_max / 2), valid for real n;
* the first discrete point has no small link before it: gamma = 2 psi_max / (n + 1);
* Eq. 9: a path of chords of length L (n = 1) turning by at most psi_max gives joint
  deflections of at most 2 [psi_max - asin(sin(psi_max) / 2)] (42.5 deg for 40 deg);
* Eq. 15-17 (variable step): beta_{n_w} + gamma_{n_{w+1}} + beta_{n_{w+1}} = psi_max, so
  gamma_{n_{w+1}} = 2 [psi_max - (n_w - 1) gamma_{n_w} / 2] / (n_{w+1} + 1).

Angles are in radians unless a name says ``_deg``. The functions accept real n >= 1 (the
paper uses n = 1.5, 1.9 and 2.9), scalars or arrays.
"""

import functools
import math
from typing import Union

from mpemda_ros import kernels
import numpy as np

Number = Union[float, np.ndarray]
GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def _check_n(n: Number) -> Number:
    if type(n) is float or type(n) is int:
        # A plain number (walk set-up, once per walk): no array round trip, same arithmetic.
        if not (math.isfinite(n) and n >= 1.0):
            raise ValueError('n must be finite and >= 1, got %r' % (n,))
        return float(n)
    n_arr = np.asarray(n, dtype=float)
    if not np.isfinite(n_arr).all() or (n_arr < 1.0).any():
        raise ValueError('n must be finite and >= 1, got %r' % (n,))
    return n_arr


def small_link_length(n: Number, psi_max: float, link_length: float) -> Number:
    """
    Return l_n of Eq. 14, L sin(psi_max / 2n) / sin(psi_max / 2).

    Parameters
    ----------
    n : float or ndarray
        Number of small links per link, real, >= 1.
    psi_max : float
        Design deflection angle, radians, in (0, pi).
    link_length : float
        L.

    """
    n_arr = _check_n(n)
    return link_length * np.sin(psi_max / (2.0 * n_arr)) / math.sin(psi_max / 2.0)


def small_link_length_by_sum(n: int, psi_max: float, link_length: float,
                             as_printed: bool = False) -> float:
    """
    Return l_n from the projection sums of Eq. 12 (odd n) and Eq. 13 (even n).

    Parameters
    ----------
    n : int
        Integer n >= 1.
    psi_max : float
        Radians.
    link_length : float
        L.
    as_printed : bool
        For even n, use Eq. 13 exactly as printed (without the factor 2 in front of the
        sum), which disagrees with Eq. 14; the default applies the factor.

    """
    if int(n) != n or n < 1:
        raise ValueError('Eq. 12/13 need an integer n >= 1, got %r' % (n,))
    n = int(n)
    if n % 2:
        i = np.arange(1, (n - 1) // 2 + 1)
        return link_length / (1.0 + 2.0 * np.sum(np.cos(i / n * psi_max)))
    i = np.arange(1, n // 2 + 1)
    projection = np.sum(np.cos((2 * i - 1) / (2.0 * n) * psi_max))
    return link_length / (projection if as_printed else 2.0 * projection)


def small_link_angle(n: Number, psi_max: float) -> Number:
    """Return gamma_n = psi_max / n (Eq. 10-11, Table 3), radians."""
    return psi_max / _check_n(n)


def link_to_small_link_angle(n: Number, psi_max: float) -> Number:
    """Return beta_n = (n - 1) psi_max / (2 n) (Eq. 10-11, Table 3), radians."""
    n_arr = _check_n(n)
    return (n_arr - 1.0) * psi_max / (2.0 * n_arr)


def first_point_angle(n: Number, psi_max: float) -> Number:
    """Return the half-angle of the first discrete point's range, 2 psi_max / (n + 1)."""
    return 2.0 * psi_max / (_check_n(n) + 1.0)


def joint_deflection_bound(psi_max: float) -> float:
    """Return Eq. 9: max(psi_i) = 2 [psi_max - asin(0.5 sin(psi_max))] for n = 1, radians."""
    return 2.0 * (psi_max - math.asin(0.5 * math.sin(psi_max)))


def variable_step_angle(n_prev: float, gamma_prev: float, n_next: Number,
                        psi_max: float) -> Number:
    """
    Return gamma_{n_{w+1}} of Eq. 17 after a step with (n_w, gamma_{n_w}).

    (n_w - 1) gamma_{n_w} / 2 + (n_{w+1} + 1) gamma_{n_{w+1}} / 2 = psi_max. For the first
    point (no small link before it) pass ``n_prev = 1``, which gives 2 psi_max / (n + 1).
    A result <= 0 means that n_{w+1} is not admissible after that step.
    """
    n_next = _check_n(n_next)
    return 2.0 * (psi_max - (n_prev - 1.0) * gamma_prev / 2.0) / (n_next + 1.0)


def cap_directions(axis: np.ndarray, half_angle: float, count: int) -> np.ndarray:
    """
    Return unit directions spread evenly over a spherical cap, shape (count + 1, 3).

    A Fibonacci spiral in equal-area steps of cos(angle), so candidates are uniform on the
    selection surface; the axis itself is the first row. ``half_angle >= pi`` gives the
    whole sphere (the free first direction of ES3/VS3).

    Parameters
    ----------
    axis : ndarray, shape (3,)
        Centre direction of the cap (need not be unit).
    half_angle : float
        Angle between the axis and the cap's rim, radians.
    count : int
        Number of spiral points besides the axis.

    """
    local = _cap_local(min(float(half_angle), math.pi), int(count))
    return local @ frame_from_axis(axis).T


@functools.lru_cache(maxsize=4096)
def _cap_local(half_angle: float, count: int) -> np.ndarray:
    k = np.arange(count) + 0.5
    cos_t = 1.0 - (1.0 - math.cos(half_angle)) * k / count
    sin_t = np.sqrt(np.clip(1.0 - cos_t * cos_t, 0.0, None))
    phi = GOLDEN_ANGLE * k
    spiral = np.column_stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])
    local = np.vstack([[0.0, 0.0, 1.0], spiral])
    local.setflags(write=False)   # cached and shared
    return local


def frame_from_axis(axis: np.ndarray) -> np.ndarray:
    """Return a rotation matrix whose third column is the unit ``axis``, shape (3, 3)."""
    return frames_from_axes(np.asarray(axis, dtype=float).reshape(1, 3))[0]


def cap_local(half_angle: float, count: int) -> np.ndarray:
    """
    Return the cap's directions about +Z (the cached spiral of :func:`cap_directions`).

    Rotating the result by ``frame_from_axis(axis)`` gives ``cap_directions(axis,
    half_angle, count)``; the array is shared and read-only, shape (count + 1, 3).
    """
    return _cap_local(min(float(half_angle), math.pi), int(count))


def frames_from_axes(axes: np.ndarray) -> np.ndarray:
    """
    Return the rotations whose third columns are the unit axes, shape (K, 3, 3).

    The frame of each axis is :func:`mpemda_ros.kernels.cap_frame`: compiled over the
    axes, or as numpy on their columns (the same bits).

    Parameters
    ----------
    axes : ndarray, shape (K, 3)
        Non-zero finite vectors (need not be unit).

    """
    axes = kernels.c_array(np.reshape(axes, (-1, 3)))   # the one signature compiled ahead
    frames = np.empty((len(axes), 3, 3))
    impl = kernels.compiled()
    if impl is not None:
        if impl.cap_frames(axes, frames):
            raise ValueError('axes must be non-zero finite vectors, got %r' % (axes,))
        return frames
    ax, ay, az = axes[:, 0], axes[:, 1], axes[:, 2]
    norm = np.sqrt(ax * ax + ay * ay + az * az)
    if not np.isfinite(norm).all() or (norm < 1e-12).any():
        raise ValueError('axes must be non-zero finite vectors, got %r' % (axes,))
    f = kernels.cap_frame(ax, ay, az)
    frames[:, 0, 0], frames[:, 1, 0], frames[:, 2, 0] = f[0], f[1], f[2]
    frames[:, 0, 1], frames[:, 1, 1], frames[:, 2, 1] = f[3], f[4], f[5]
    frames[:, 0, 2], frames[:, 1, 2], frames[:, 2, 2] = f[6], f[7], f[8]
    return frames


def rotate_local(local: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """
    Rotate per-axis local direction sets: ``local[k] @ frame_from_axis(axes[k]).T``.

    Parameters
    ----------
    local : ndarray, shape (K, M, 3)
        Directions about +Z (rows of :func:`cap_local`).
    axes : ndarray, shape (K, 3)
        The axes that +Z is turned onto.

    Returns
    -------
    ndarray, shape (K, M, 3)

    """
    if len(axes) == 1:
        # One axis (a walk run alone): a 2-D product, without the batched matmul's overhead.
        return (local[0] @ frame_from_axis(axes[0]).T)[None]
    return np.matmul(local, frames_from_axes(axes).transpose(0, 2, 1))
