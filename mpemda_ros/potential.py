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

import numpy as np

#: Breakpoints of Eq. 7.
D_MIN, D_CUBIC, D_EXP = 0.1, 0.8, 2.5
F_FLOOR = -100.0
JOINS = ('paper', 'continuous')

_JUMP = (-18811.0 * np.exp(-9.0 * D_CUBIC) + D_CUBIC) - (
    -276.0 * D_CUBIC ** 3 + 456.0 * D_CUBIC ** 2 - 83.0 * D_CUBIC - 96.0)


def distance_potential(distance: np.ndarray, join: str = 'paper') -> np.ndarray:
    """
    Convert distances to potentials by Eq. 7.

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
    if join not in JOINS:
        raise ValueError('join must be one of %s, got %r' % (JOINS, join))
    d = np.asarray(distance, dtype=float)
    # Evaluate each section only where it applies: exp(-9 d) underflows harmlessly, but the
    # cubic must not leak outside (0.1, 0.8].
    out = d.copy()
    if not d.size or d.min() > D_EXP:
        return out        # all in the linear section (d_aim far from the target, say)
    # The other sections on the points at or below 2.5 only, each formula on its own
    # points (as few array operations as possible: the planner calls this per step).
    near = d <= D_EXP
    dn = d[near]
    f = np.multiply(dn, -9.0)
    np.exp(f, out=f)
    f *= -18811.0
    f += dn                                      # -18811 exp(-9 d) + d
    low = dn <= D_CUBIC
    if low.any():
        dl = dn[low]
        cubic = ((-276.0 * dl + 456.0) * dl - 83.0) * dl - 96.0
        if join == 'continuous':
            cubic += _JUMP * (dl - D_MIN) / (D_CUBIC - D_MIN)
        f[low] = cubic
        f[dn <= D_MIN] = F_FLOOR
    out[near] = f
    return out


def aim_distance(points: np.ndarray, target: np.ndarray, form: str = 'squared') -> np.ndarray:
    """
    Return d_aim of Section II.C for points, shape (M,).

    Parameters
    ----------
    points : ndarray, shape (M, 3)
        Query points.
    target : array_like, shape (3,)
        The attraction point (the goal, or the end of the straight feed for backward plans).
    form : {'squared', 'euclidean'}
        ``'squared'``: |p - target|^2 as printed; ``'euclidean'``: |p - target|.

    """
    delta = np.asarray(points, float) - np.asarray(target, float)
    squared = np.einsum('ij,ij->i', delta, delta)
    if form == 'squared':
        return squared
    if form == 'euclidean':
        return np.sqrt(squared)
    raise ValueError('form must be squared or euclidean, got %r' % (form,))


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
