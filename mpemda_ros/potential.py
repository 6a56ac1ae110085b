"""
Distance -> potential conversion of Eq. 7 and the total potential E = f(d_aim) - f(d_obs).

Eq. 7 maps a distance d to a potential in four sections::

    f(d) = d                                  d > 2.5
         = -18811 exp(-9 d) + d               0.8 < d <= 2.5
         = -276 d^3 + 456 d^2 - 83 d - 96     0.1 < d <= 0.8
         = -100                               d <= 0.1

and Section II.D uses it for both terms: E_aim = f(d_aim), E_obs = f(d_obs),
E = E_aim - E_obs (small near the target, large near obstacles).

Two facts about the printed equations (paper_notes.md, points 1 and 3), both options here:

* The join at d = 0.8 jumps: the cubic gives f(0.8) = -11.872 and the exponential
  f(0.8+) = -13.244, so f is not monotone there. ``join='paper'`` keeps the printed sections;
  ``join='continuous'`` adds to the cubic section the linear correction
  ``-1.372 (d - 0.1) / 0.7`` that keeps f(0.1) = -100 and meets the exponential at 0.8
  (the cubic's slope there, 116.7, stays positive, so f is monotone).
* Section II.C prints d_aim = (x - 20)^2 + y^2 + z^2, squared, while calling it a distance;
  ``aim_distance='squared'`` follows the print, ``'euclidean'`` the word. The squared form
  reproduces Table 4 better (measured in test_potential / the README) and is the default.
"""

from mpemda_ros import kernels
#: Breakpoints and floor of Eq. 7 (kept with the sections in mpemda_ros.kernels).
from mpemda_ros.kernels import D_CUBIC, D_EXP, D_MIN, F_FLOOR  # noqa: F401
import numpy as np

JOINS = ('paper', 'continuous')
FORMS = ('squared', 'euclidean')


def join_flag(join: str) -> bool:
    """Return whether ``join`` (one of :data:`JOINS`) is the continuous one."""
    if join not in JOINS:
        raise ValueError('join must be one of %s, got %r' % (JOINS, join))
    return join == 'continuous'


def form_flag(form: str) -> bool:
    """Return whether ``form`` (one of :data:`FORMS`) is the squared d_aim."""
    if form not in FORMS:
        raise ValueError('form must be squared or euclidean, got %r' % (form,))
    return form == 'squared'


def distance_potential(distance: np.ndarray, join: str = 'paper') -> np.ndarray:
    """
    Convert distances to potentials by Eq. 7.

    The sections are :func:`mpemda_ros.kernels.potential` (one source with the compiled
    field), here as numpy on the array.

    Parameters
    ----------
    distance : array_like, shape (M,)
        Distances d >= 0 (d_aim or d_obs).
    join : {'paper', 'continuous'}
        How the jump of the printed equation at d = 0.8 is treated (module docstring).

    Returns
    -------
    ndarray, shape (M,)
        f(d).

    """
    continuous = join_flag(join)
    d = np.asarray(distance, dtype=float)
    if not d.size or d.min() > D_EXP:
        return d.copy()   # all in the linear section (d_aim far from the target, say)
    return np.asarray(kernels.potential(d, continuous), dtype=float)


def aim_distance(points: np.ndarray, target: np.ndarray, form: str = 'squared') -> np.ndarray:
    """
    Return d_aim of Section II.C for points, shape (M,).

    :func:`mpemda_ros.kernels.aim` as numpy on the columns.

    Parameters
    ----------
    points : ndarray, shape (M, 3)
        Query points.
    target : array_like, shape (3,) or (M, 3)
        The attraction point (the goal, or the end of the straight feed for backward
        plans), or one per point.
    form : {'squared', 'euclidean'}
        ``'squared'``: |p - target|^2 as printed; ``'euclidean'``: |p - target|.

    """
    squared = form_flag(form)
    p = np.asarray(points, float)
    t = np.asarray(target, float)
    return kernels.aim(p[:, 0], p[:, 1], p[:, 2], t[..., 0], t[..., 1], t[..., 2], squared)


def total_potential(d_aim: np.ndarray, d_obs: np.ndarray, join: str = 'paper') -> np.ndarray:
    """
    Return E = f(d_aim) - f(d_obs) of Section II.D, shape (M,).

    Parameters
    ----------
    d_aim, d_obs : ndarray, shape (M,)
        Distance to the attraction point (already in the chosen form) and to the obstacles.
    join : {'paper', 'continuous'}
        Treatment of the jump of Eq. 7 at 0.8.

    """
    return distance_potential(d_aim, join) - distance_potential(d_obs, join)
