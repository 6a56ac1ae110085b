"""
Honest evaluation of a path, shared by every planner (Eq. 8, Table 4).

* P_long: the length of the whole path from the start point, through the straight feed, to
  the goal (Table 4's P_long includes the 7 of the straight feed: 20 < P_long < 23). With a
  committed prefix (``problem.committed``) the path holds it too, and every metric below is
  that of the whole path, prefix included.
* max psi: the largest joint deflection over the whole follow-the-leader motion
  (:mod:`mpemda_ros.follow`), not the angle between path segments: the step rule of Eq. 9-14
  alone does not guarantee the limit for n > 1 (docs/paper_notes.md, point 4). Computed on the
  chord family of the path (:mod:`mpemda_ros.sweep`), which holds every link pose of the
  motion; test_sweep checks it against the densely sampled motion.
* min d_obs: the smallest obstacle distance along every segment of the path, not only at its
  vertices (a guaranteed lower bound within ``spacing``).
* J of Eq. 8::

      J = [psi_limit - max psi] [min d_obs - clearance]^3 / (P_long - P_min)^3

  with the paper's psi_limit = 42.5, clearance = 0.6 and P_min = 20 (the straight distance
  from the start point to the goal); Table 4 prints 100 J. J is reported as 0 when a
  constraint fails (the formula has no meaning there).
* The three constraints: max psi < psi_limit, min d_obs > clearance, P_min < P_long < P_max,
  with P_max = straight_length + N L (23 in the paper: a longer path pushes the platform
  past its straight feed before the tip reaches the goal).
"""

import math
from typing import Any, Optional, Sequence, Tuple

from mpemda_ros import follow, selection, sweep
from mpemda_ros.problem import PathMetrics, PlanningProblem
import numpy as np

#: Sampling spacing along the path for min d_obs.
PATH_SPACING = 0.01


def path_length(path: np.ndarray) -> float:
    """Return the length of a polyline of shape (K, 3)."""
    path = np.asarray(path, float)
    if len(path) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))


def path_min_distance(scene, path: np.ndarray, spacing: float = PATH_SPACING) -> float:
    """
    Return the minimum obstacle distance along a polyline (a lower bound within ``spacing``).

    Parameters
    ----------
    scene : Scene
        Provides ``segment_distance``.
    path : ndarray, shape (K, 3)
        The polyline; a single point is evaluated as such.
    spacing : float
        Sampling spacing along the segments.

    """
    path = np.asarray(path, float)
    if len(path) == 0:
        return float('nan')
    if len(path) == 1:
        return float(scene.distance(path)[0])
    return float(np.min(scene.segment_distance(path[:-1], path[1:], spacing)))


def junction_in_range(along: Any, length: Any, cos_junction: Any) -> Any:
    """
    Return whether first planned steps (seen forward, from the junction) are in range.

    A step of length ``length`` whose component along the junction direction (+X, the
    straight feed's, or the last committed segment's) is ``along`` must lie within the
    first point's range 2 psi_max / (n + 1) about it (arccos ``cos_junction``; -inf: no
    junction); a zero step counts as in range. Plain numbers or arrays.
    """
    close = length < 1e-12
    return close | (along / np.where(close, 1.0, length) >= cos_junction - 1e-9)


def first_step_in_range(problem: PlanningProblem, path: np.ndarray, n: float = 1.0) -> bool:
    """
    Return whether a path's first planned segment lies in the junction's selection range.

    The path begins with ``problem.prefix``; its next segment, from ``problem.junction``,
    must make at most the first point's angle 2 psi_max / (n + 1) (Eq. 9-14's range of the
    first discrete point, :func:`mpemda_ros.selection.first_point_angle`) with
    ``problem.junction_direction``. n = 1 is the widest range (psi_max). A path that ends
    at the junction counts as in range.
    """
    path = np.asarray(path, float).reshape(-1, 3)
    index = len(problem.prefix) - 1
    if index + 1 >= len(path):
        return True
    delta = path[index + 1] - problem.junction
    limit = float(selection.first_point_angle(
        float(n), math.radians(problem.config.robot.psi_max_deg)))
    return bool(junction_in_range(float(delta @ problem.junction_direction),
                                  float(np.linalg.norm(delta)), math.cos(limit)))


def objective_J(P_long: float, max_psi_deg: float, min_d_obs: float,
                length_bounds: Tuple[float, float], psi_limit_deg: float = 42.5,
                clearance: float = 0.6) -> Tuple[float, bool, bool, bool]:
    """
    Return (J, psi_ok, clearance_ok, length_ok) of Eq. 8.

    Parameters
    ----------
    P_long, max_psi_deg, min_d_obs : float
        The path's metrics.
    length_bounds : (float, float)
        (P_min, P_max), 20 and 23 in the paper.
    psi_limit_deg, clearance : float
        The limits of Eq. 8.

    """
    psi_ok = bool(max_psi_deg < psi_limit_deg)
    clearance_ok = bool(min_d_obs > clearance)
    length_ok = bool(length_bounds[0] < P_long < length_bounds[1])
    if not (psi_ok and clearance_ok and length_ok):
        return 0.0, psi_ok, clearance_ok, length_ok
    J = (psi_limit_deg - max_psi_deg) * (min_d_obs - clearance) ** 3 / \
        (P_long - length_bounds[0]) ** 3
    return float(J), psi_ok, clearance_ok, length_ok


def paths_min_distance(scene, paths: Sequence[np.ndarray], spacing: float = PATH_SPACING,
                       with_upper: bool = False):
    """
    Return :func:`path_min_distance` of several polylines, shape (P,).

    All their segments go through one ``segment_distance`` call (a sweep evaluates dozens of
    candidate paths: one call instead of one per path, same values).

    Parameters
    ----------
    scene : Scene
        Provides ``distance`` and ``segment_distance``.
    paths : sequence of ndarray, shape (K_p, 3)
        The polylines (an empty one gives nan, a single point its distance).
    spacing : float
        Sampling spacing along the segments.
    with_upper : bool
        Also return the smallest sampled distance of each path (P,), an upper bound of its
        true minimum, hence of :func:`path_min_distance` at any spacing: ``(lower, upper)``.

    """
    arrays = [np.asarray(p, float).reshape(-1, 3) for p in paths]
    out = np.full(len(arrays), np.nan)
    upper = np.full(len(arrays), np.nan)
    multi = [k for k, a in enumerate(arrays) if len(a) >= 2]
    single = [k for k, a in enumerate(arrays) if len(a) == 1]
    if single:
        out[single] = upper[single] = scene.distance(
            np.concatenate([arrays[k] for k in single]))
    if multi:
        starts = np.concatenate([arrays[k][:-1] for k in multi])
        ends = np.concatenate([arrays[k][1:] for k in multi])
        low, high = scene.segment_distance(starts, ends, spacing, with_upper=True)
        offsets = np.cumsum([0] + [len(arrays[k]) - 1 for k in multi[:-1]])
        out[multi] = np.minimum.reduceat(low, offsets)
        upper[multi] = np.minimum.reduceat(high, offsets)
    return (out, upper) if with_upper else out


def arm_model(problem: PlanningProblem) -> 'follow.ArmModel':
    """Return the follow-the-leader arm of a problem."""
    return follow.ArmModel(num_links=problem.config.robot.num_links,
                           link_length=problem.config.robot.link_length)


def evaluate_path(problem: PlanningProblem, path: np.ndarray,
                  motion: Optional['follow.Motion'] = None,
                  body: bool = False, with_motion: bool = True,
                  min_d_obs: Optional[float] = None) -> PathMetrics:
    """
    Evaluate a whole path (start point -> straight feed -> goal) honestly.

    Parameters
    ----------
    problem : PlanningProblem
        Scene, limits and arm.
    path : ndarray, shape (K, 3)
        The whole path.
    motion : follow.Motion or sweep.Sweep, optional
        A motion (or sweep) already computed for ``path``; default: the chord sweep of
        :func:`mpemda_ros.sweep.sweep_limits`.
    body : bool
        Also compute the whole-body clearance over the motion (slower).
    with_motion : bool
        False skips the motion (for paths already known to fail): max psi is then nan and
        the path counts as infeasible.
    min_d_obs : float, optional
        :func:`path_min_distance` of ``path`` if already known (:func:`paths_min_distance`).

    Returns
    -------
    PathMetrics
        With J = 0 when a constraint fails.

    """
    cfg = problem.config
    path = np.asarray(path, float)
    P_long = path_length(path)
    min_d = path_min_distance(problem.scene, path) if min_d_obs is None else float(min_d_obs)
    if not with_motion:
        J, _, clearance_ok, length_ok = objective_J(
            P_long, 0.0, min_d, problem.length_bounds, cfg.robot.psi_limit_deg,
            cfg.robot.clearance)
        return PathMetrics(P_long=P_long, max_psi_deg=float('nan'), min_d_obs=min_d, J=0.0,
                           J100=0.0, psi_ok=False, clearance_ok=clearance_ok,
                           length_ok=length_ok, feasible=False, platform_ok=False)
    if motion is None:
        try:
            # The chord sweep gives max psi and the body clearance of the whole motion
            # without sampling it (mpemda_ros.sweep); the sampled motion is for streaming.
            motion = sweep.sweep_limits(path, arm_model(problem), problem.straight_length,
                                        scene=problem.scene if body else None)
        except ValueError:
            # The arm cannot follow this path to its end (e.g. the platform would have to
            # leave its rail): no deflection is defined, so the path is infeasible.
            motion = None
    max_psi = float('inf') if motion is None else float(motion.max_psi_deg)
    J, psi_ok, clearance_ok, length_ok = objective_J(
        P_long, max_psi, min_d, problem.length_bounds, cfg.robot.psi_limit_deg,
        cfg.robot.clearance)
    # A motion whose tip jumps over the goal (a hairpin of the chord construction) never
    # ends there: not feasible, whatever the three constraints say (max psi is kept).
    reaches_goal = motion is None or motion.tip_error <= follow.TIP_TOLERANCE
    if not reaches_goal:
        J = 0.0
    body_clearance = float(motion.min_body_clearance) if body and motion is not None \
        else float('nan')
    return PathMetrics(P_long=P_long, max_psi_deg=max_psi, min_d_obs=min_d, J=J,
                       J100=100.0 * J, psi_ok=psi_ok, clearance_ok=clearance_ok,
                       length_ok=length_ok,
                       feasible=psi_ok and clearance_ok and length_ok and reaches_goal,
                       min_body_clearance=body_clearance,
                       platform_ok=motion is not None and bool(motion.platform_ok))
