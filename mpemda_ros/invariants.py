"""
The last check before a plan is published: it keeps the limits its result claims.

:func:`check_plan` recomputes, independently of the planner and of the metrics it
attached to the result, what the published messages will carry:

* the path: finite, from the start point to the goal, its length within the feed reach;
  with a committed prefix (``problem.committed``) it begins with exactly the prefix
  (start, knee, committed points: the arm is moving along it);
* its clearance two ways: the guaranteed lower bound of
  :func:`mpemda_ros.evaluation.path_min_distance` must reach the required ``clearance``,
  and a dense sampling of ``scene.distance`` (spacing :data:`DENSE_SPACING`, no
  segment bound involved) must reach both the clearance and the claimed ``min_d_obs``
  (a lower bound can never exceed a sampled distance);
* the motion that will be published (the joint positions of
  :func:`mpemda_ros.follow.compute_motion`): its deflections psi_i recomputed from the
  joint positions (the angle between consecutive link vectors, link 0 being +X) and from
  the published yaw/pitch (``cos psi = cos alpha cos theta``, Eq. 1) must stay below
  ``psi_limit_deg`` and not exceed the claimed ``max_psi_deg``; every link must have
  length L (the joints lie on the path) and the tip must end on the goal.

A non-empty list of violations means the plan must not be published as a success; the
node reports it on ``/diagnostics`` (ERROR ``INVARIANT_VIOLATED``) and in its log.
"""

import math
from typing import List, Optional

from mpemda_ros import evaluation, kernels
import numpy as np

#: Sampling spacing of the sampled clearance check (m): an independent cross-check of the
#: planner's guaranteed bound, not a second bound (0.02: ~700 queries for the paper path,
#: a few ms even against a 1e5-point cloud).
DENSE_SPACING = 0.02
#: A sampled distance may lie below the claimed lower bound by rounding only (m).
DISTANCE_TOLERANCE = 1e-6
#: The published (sampled) motion may exceed the claimed max psi by this much (deg).
PSI_TOLERANCE_DEG = 0.05
#: Link length and end-point tolerances (m).
GEOMETRY_TOLERANCE = 1e-5


def dense_samples(path: np.ndarray, spacing: float = DENSE_SPACING) -> np.ndarray:
    """
    Return the points (M, 3) that :func:`dense_min_distance` evaluates.

    The path's first point, then ``a + (k / count) (b - a)`` for k = 1..count on every
    segment ab, count = ceil(|ab| / spacing) (at least 1). All segments at once, with the
    same operations per point as one segment at a time: the same points to the bit
    (test_invariants holds it to the per-segment loop).
    """
    path = np.asarray(path, float).reshape(-1, 3)
    if len(path) < 2:
        return path.copy()
    steps = path[1:] - path[:-1]
    # |ab| as np.linalg.norm takes it (sqrt of the dot product), segment by segment.
    counts = np.array([max(1, int(math.ceil(math.sqrt(v.dot(v)) / spacing))) for v in steps])
    seg = np.repeat(np.arange(len(steps)), counts)
    k = np.arange(1, len(seg) + 1) - np.repeat(np.cumsum(counts) - counts, counts)
    t = (k / counts[seg])[:, None]
    return np.concatenate([path[:1], path[:-1][seg] + t * steps[seg]])


def dense_min_distance(scene, path: np.ndarray, spacing: float = DENSE_SPACING) -> float:
    """
    Return the smallest ``scene.distance`` over points sampled every ``spacing`` on a path.

    An upper estimate of the true minimum (it is a minimum over samples), computed without
    the Lipschitz segment bound that the planner's evaluation uses (:func:`dense_samples`).
    """
    path = np.asarray(path, float).reshape(-1, 3)
    if len(path) == 0:
        return float('nan')
    return float(np.min(scene.distance(dense_samples(path, spacing))))


def _link_cosines(joints: np.ndarray) -> tuple:
    """
    Return the link lengths (F, N) and cos psi_i (F, N) of joints (F, N+1, 3).

    Column 0 is link 1 against the platform axis +X, column i (i > 0) link i+1 against
    link i; nan where a link has zero length. Compiled: the same sums in one call
    (:func:`mpemda_ros.kernels.link_cosines`).
    """
    impl = kernels.compiled()
    if impl is not None:
        lengths, cosines = np.empty((2, joints.shape[0], joints.shape[1] - 1))
        impl.link_cosines(kernels.c_array(joints), lengths, cosines)
        return lengths, cosines
    links = np.diff(joints, axis=1)
    lengths = np.sqrt(np.einsum('fnk,fnk->fn', links, links))
    safe = np.where(lengths > 0.0, lengths, np.nan)
    first = links[:, 0, 0] / safe[:, 0]                                  # against +X
    between = np.einsum('fnk,fnk->fn', links[:, 1:], links[:, :-1]) / (safe[:, 1:] *
                                                                       safe[:, :-1])
    return lengths, np.concatenate([first[:, None], between], axis=1)


def _angle_cosines(positions: np.ndarray) -> np.ndarray:
    """Return cos psi_i = cos alpha_i cos theta_i (F, N) of setpoints (F, 1 + 2N) (Eq. 1)."""
    return np.cos(positions[:, 1::2]) * np.cos(positions[:, 2::2])


def _degrees(cosines: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(cosines, -1.0, 1.0)))


def psi_from_joints(joints: np.ndarray) -> np.ndarray:
    """
    Return the deflections psi_i (F, N) in degrees from joint positions (F, N+1, 3).

    psi_1 is the angle of link 1 against the platform axis +X, psi_i (i > 1) the angle
    between link i and link i-1.
    """
    return _degrees(_link_cosines(np.asarray(joints, float))[1])


def psi_from_angles(positions: np.ndarray) -> np.ndarray:
    """Return psi_i (F, N) in degrees from published setpoints (F, 1 + 2N) (Eq. 1)."""
    return _degrees(_angle_cosines(np.asarray(positions, float)))


def check_plan(problem, result, motion: Optional[object]) -> List[str]:
    """
    Return the invariant violations of a plan about to be published (empty: publish).

    Parameters
    ----------
    problem : PlanningProblem
        The request: scene, start, goal, straight feed and the limits in ``config``.
    result : PlanResult
        The planner's result; its ``metrics`` are the claims checked.
    motion : follow.Motion or None
        The motion that will be published (None: it could not be computed).

    Returns
    -------
    list of str
        One message per violated invariant.

    """
    config = problem.config
    path = np.asarray(result.path, float).reshape(-1, 3)
    metrics = result.metrics
    problems: List[str] = []
    if metrics is None:
        return ['the result carries no metrics']
    if len(path) < 2 or not np.all(np.isfinite(path)):
        return ['the path is empty or not finite']
    if np.linalg.norm(path[0] - np.asarray(problem.start, float)) > GEOMETRY_TOLERANCE:
        problems.append('the path starts at %s, not at the start point %s'
                        % (np.round(path[0], 4).tolist(),
                           np.round(np.asarray(problem.start, float), 4).tolist()))
    if np.linalg.norm(path[-1] - np.asarray(problem.goal, float)) > GEOMETRY_TOLERANCE:
        problems.append('the path ends at %s, not at the goal %s'
                        % (np.round(path[-1], 4).tolist(),
                           np.round(np.asarray(problem.goal, float), 4).tolist()))
    prefix = getattr(problem, 'committed', None)
    if prefix is not None:
        fixed = problem.prefix
        if len(path) <= len(fixed) or \
                np.max(np.abs(path[:len(fixed)] - fixed)) > GEOMETRY_TOLERANCE:
            problems.append('the path does not begin with the committed prefix (%d points)'
                            % len(fixed))
    length = evaluation.path_length(path)
    upper = problem.length_bounds[1]
    if length >= upper + GEOMETRY_TOLERANCE:
        problems.append('path length %.4f m >= the feed reach %.4f m' % (length, upper))
    clearance = float(config.robot.clearance)
    bound = evaluation.path_min_distance(problem.scene, path)
    if not bound >= clearance:
        problems.append('path clearance (lower bound) %.4f m < required %.4f m'
                        % (bound, clearance))
    dense = dense_min_distance(problem.scene, path)
    if not dense > clearance:
        problems.append('sampled path clearance %.4f m <= required %.4f m' % (dense, clearance))
    if not dense >= float(metrics.min_d_obs) - DISTANCE_TOLERANCE:
        problems.append('sampled path clearance %.4f m < claimed min d_obs %.4f m'
                        % (dense, metrics.min_d_obs))
    if motion is None:
        problems.append('no follow-the-leader motion for the path')
        return problems
    joints = np.asarray(motion.joints, float)
    positions = np.asarray(motion.positions, float)
    if not (np.all(np.isfinite(joints)) and np.all(np.isfinite(positions))):
        problems.append('the motion holds non-finite values')
        return problems
    # The largest psi is the arccos of the smallest cosine (arccos decreases): one arccos.
    links, cosines = _link_cosines(joints)
    worst = float(np.max(np.abs(links - float(config.robot.link_length))))
    if worst > GEOMETRY_TOLERANCE:
        problems.append('a link of the motion is %.6f m off its length %.4f m'
                        % (worst, config.robot.link_length))
    tip = float(np.linalg.norm(joints[-1, -1] - np.asarray(problem.goal, float)))
    if tip > GEOMETRY_TOLERANCE:
        problems.append('the motion ends with the tip %.6f m from the goal' % tip)
    if np.isnan(cosines).any():
        psi = float('nan')
    else:
        psi = float(_degrees(min(cosines.min(), _angle_cosines(positions).min())))
    if not psi < float(config.robot.psi_limit_deg):
        problems.append('motion max psi %.3f deg >= limit %.3f deg'
                        % (psi, config.robot.psi_limit_deg))
    if not psi <= float(metrics.max_psi_deg) + PSI_TOLERANCE_DEG:
        problems.append('motion max psi %.3f deg > claimed %.3f deg'
                        % (psi, metrics.max_psi_deg))
    return problems
