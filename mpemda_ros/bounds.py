"""
Bounds of J (Eq. 8) that let a search skip work: used by AUTO and by the COMPLETE stage.

* :func:`J_upper_bound`: J of a whole path from a lower bound of its max psi and its
  coarse path clearance, without its motion;
* :class:`CompletionBound`: J of every completion of an unfinished search branch (a walk
  of AUTO, a lattice state of :mod:`mpemda_ros.planners.complete`);
* :func:`max_psi_lower_bound`: max psi from a subsample of the sweep's grid.

They sit below the planners (layer 2) because two searches of different layers prune with
them: AUTO in :mod:`mpemda_ros.pipeline` and the COMPLETE planner.
"""

import math
from typing import Any, Optional

from mpemda_ros.evaluation import arm_model, objective_J, path_length, path_min_distance
from mpemda_ros.problem import PlanningProblem
from mpemda_ros.sweep import sweep_limits
import numpy as np


def J_upper_bound(problem: PlanningProblem, path: np.ndarray,
                  max_psi_lower: float = 0.0, min_d_obs: Optional[float] = None) -> float:
    """
    Return an upper bound of J for a path without computing its whole motion.

    Used to skip the motion of sweep candidates that cannot beat the best one found.

    Parameters
    ----------
    problem : PlanningProblem
        Limits and scene.
    path : ndarray, shape (K, 3)
        The whole path.
    max_psi_lower : float
        A lower bound of the path's max psi in degrees (0, or
        :func:`max_psi_lower_bound`).
    min_d_obs : float, optional
        :func:`~mpemda_ros.evaluation.path_min_distance` of ``path`` if already known.

    """
    cfg = problem.config
    P_long = path_length(path)
    min_d = path_min_distance(problem.scene, path) if min_d_obs is None else float(min_d_obs)
    J, _, _, _ = objective_J(P_long, max_psi_lower, min_d, problem.length_bounds,
                             cfg.robot.psi_limit_deg, cfg.robot.clearance)
    return J


class CompletionBound:
    """
    An upper bound of J over every completion of unfinished walks (AUTO's early stop).

    A walk from its origin to its target has so far ``travelled`` and is ``remaining``
    away; the path it would end with passes through every discrete point chosen so far.
    Hence, by the triangle inequality and because min d_obs is a minimum along the path:

    * P_long >= |start - knee| + committed + travelled + remaining (the planned part runs
      from the junction, the knee or the end of the committed prefix of length
      ``committed``, to the goal, in either planning direction);
    * min d_obs <= the smallest d_obs at the chosen points (the lower bound of
      :func:`~mpemda_ros.evaluation.path_min_distance` cannot exceed any sampled distance);
    * max psi >= ``max_psi_low``, 0 or the largest deflection at the vertex events that the
      walk has fixed already (both batches of :mod:`mpemda_ros.planners.mpemda`: the chord
      pair from a chosen point toward the goal, once it lies within the planned part,
      ``vertex_deflections``; the sweep of the evaluation samples every vertex event,
      :func:`mpemda_ros.sweep.sweep_limits`).

    J of Eq. 8 grows with min d_obs and falls with P_long (above P_min), and is 0 when a
    constraint fails, so ``(psi_limit - psi) (d - clearance)^3 / (P - P_min)^3`` with those bounds
    is at least the J of any completion (0 when ``d <= clearance`` or ``P >= P_max``, inf
    when ``P <= P_min``). A walk whose bound lies below :attr:`best_J`, the best J of the
    candidates already evaluated, cannot win and is abandoned.
    """

    def __init__(self, problem: PlanningProblem) -> None:
        cfg = problem.config
        self.best_J = 0.0
        # The prefix before the planned part: the straight feed and the committed rows.
        self._feed = float(np.linalg.norm(problem.knee - np.asarray(problem.start, float))) + \
            problem.committed_length
        self._low, self._high = problem.length_bounds
        self._psi_limit = float(cfg.robot.psi_limit_deg)
        self._clearance = float(cfg.robot.clearance)

    def upper(self, travelled: np.ndarray, remaining: np.ndarray,
              min_d_obs: np.ndarray, max_psi_low: Any = 0.0) -> np.ndarray:
        """
        Return the bound of J for walks (W,) from their travelled, remaining and min d_obs.

        Parameters
        ----------
        travelled, remaining, min_d_obs : ndarray, shape (W,)
            Planned length so far, straight distance to the target and the smallest d_obs
            at the chosen points (inf while none is chosen).
        max_psi_low : float or ndarray, shape (W,)
            A lower bound of each completion's max psi (degrees, class docstring).

        """
        p_long = self._feed + np.asarray(travelled, float) + np.asarray(remaining, float)
        excess = np.asarray(min_d_obs, float) - self._clearance
        over = p_long - self._low
        margin = self._psi_limit - np.asarray(max_psi_low, float)
        with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
            bound = margin * excess ** 3 / over ** 3
        bound = np.where(over <= 0.0, np.inf, bound)
        return np.where((excess <= 0.0) | (p_long >= self._high) | (margin <= 0.0), 0.0,
                        bound)

    def reason(self, steps: int, travelled: float, remaining: float, min_d_obs: float,
               max_psi_low: float = 0.0) -> str:
        """Return the reason recorded for a walk abandoned after ``steps`` steps."""
        upper = float(self.upper(travelled, remaining, min_d_obs, max_psi_low))
        return 'abandoned after step %d: no completion can score J above %.4f, below the ' \
            'best J %.4f found' % (steps, upper, self.best_J) + \
            (' (max psi >= %.2f deg)' % max_psi_low if max_psi_low > 0.0 else '')

    def hopeless(self, travelled: np.ndarray, remaining: np.ndarray,
                 min_d_obs: np.ndarray, max_psi_low: Any = 0.0) -> np.ndarray:
        """Return which walks (W,) cannot beat :attr:`best_J` (none while it is 0)."""
        if self.best_J <= 0.0:
            return np.zeros(np.shape(travelled), bool)
        return self.upper(travelled, remaining, min_d_obs, max_psi_low) < self.best_J

    def hopeless_one(self, travelled: float, remaining: float, min_d_obs: float,
                     max_psi_low: float = 0.0) -> bool:
        """Return :meth:`hopeless` of one walk, in plain floats (a VS walk asks every step)."""
        if self.best_J <= 0.0:
            return False
        p_long = self._feed + travelled + remaining
        excess = min_d_obs - self._clearance
        margin = self._psi_limit - max_psi_low
        if excess <= 0.0 or p_long >= self._high or margin <= 0.0:
            return True                       # every completion fails: J = 0
        over = p_long - self._low
        if over <= 0.0 or math.isinf(excess):
            return False
        return margin * excess ** 3 / over ** 3 < self.best_J


def max_psi_lower_bound(problem: PlanningProblem, path: np.ndarray,
                        subsample: int = 12) -> float:
    """
    Return a lower bound of the evaluated max psi (degrees) from a coarse sample.

    Every ``subsample``-th chord of the sweep's grid (:func:`mpemda_ros.sweep.sweep_limits`):
    a subset of the samples of the full evaluation, so its largest deflection cannot exceed
    the evaluated one (up to rounding); 0 when the motion cannot be computed.
    """
    try:
        coarse = sweep_limits(path, arm_model(problem), problem.straight_length,
                              subsample=subsample)
    except ValueError:
        return 0.0
    return float(coarse.max_psi_deg)
