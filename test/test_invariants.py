"""The invariant's motion checks: max psi and link lengths as the per-angle formulas give."""

import dataclasses
import math
import re

from mpemda_ros import follow, invariants, pipeline
from mpemda_ros.node import FEED_STEP
from mpemda_ros.problem import PlanStatus
import numpy as np
import pytest


@pytest.fixture(scope='module')
def plan_and_motion(paper_problem):
    """Return (problem, result, motion) of an ES3 plan of the paper scene."""
    problem = paper_problem
    result = pipeline.plan(problem)
    assert result.status is PlanStatus.SUCCEEDED
    motion = follow.compute_motion(result.path, follow.ArmModel(), 7.0, feed_step=FEED_STEP)
    return problem, result, motion


def _claimed_violation(problem, result, motion):
    """Return the motion max psi that check_plan reports against a claim of 0 deg."""
    lie = dataclasses.replace(result, metrics=dataclasses.replace(result.metrics,
                                                                  max_psi_deg=0.0))
    found = [v for v in invariants.check_plan(problem, lie, motion) if 'claimed 0.000' in v]
    assert len(found) == 1
    return float(re.search(r'motion max psi ([0-9.]+) deg', found[0]).group(1))


def test_max_psi_is_the_largest_per_angle_deflection(plan_and_motion):
    problem, result, motion = plan_and_motion
    truth = max(invariants.psi_from_joints(motion.joints).max(),
                invariants.psi_from_angles(motion.positions).max())
    assert _claimed_violation(problem, result, motion) == pytest.approx(truth, abs=1e-3)


def test_a_bent_published_joint_is_caught(plan_and_motion):
    # Move one joint of one frame sideways: a sharper bend there, and two links off length.
    problem, result, motion = plan_and_motion
    joints = motion.joints.copy()
    frame = len(joints) // 2
    joints[frame, 4] += np.array([0.0, 1.2, 0.0])
    bent = dataclasses.replace(motion, joints=joints)
    truth = invariants.psi_from_joints(joints).max()
    assert truth > invariants.psi_from_joints(motion.joints).max() + 5.0
    assert _claimed_violation(problem, result, bent) == pytest.approx(truth, abs=1e-3)
    found = invariants.check_plan(problem, result, bent)
    assert any('off its length' in v for v in found)
    assert any('motion max psi' in v and 'limit' in v for v in found) == (truth >= 42.5)


def test_a_zero_length_link_is_a_violation(plan_and_motion):
    problem, result, motion = plan_and_motion
    joints = motion.joints.copy()
    joints[3, 2] = joints[3, 1]
    found = invariants.check_plan(problem, result, dataclasses.replace(motion, joints=joints))
    assert any('off its length' in v for v in found)
    assert any('motion max psi nan' in v for v in found)


class _Recording:
    """A scene whose distance is the distance to the origin; it keeps the points asked."""

    def distance(self, points):
        self.points = np.array(points)
        return np.linalg.norm(points, axis=1)


@pytest.mark.parametrize('path', [
    [[0.0, 0, 0], [7, 0, 0], [7, 0, 0], [8.3, 1.2, -0.4], [8.3, 1.2, 0.6]],
    [[1.0, 2.0, 3.0]],
    [[0.0, 0, 0], [0.001, 0, 0]]])
def test_dense_sampling_points_every_spacing_on_each_segment(path):
    path = np.asarray(path, float)
    scene = _Recording()
    spacing = 0.01
    found = invariants.dense_min_distance(scene, path, spacing)
    truth = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        count = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing)))
        truth += [a + (k / count) * (b - a) for k in range(1, count + 1)]
    np.testing.assert_allclose(scene.points, truth, atol=1e-12)
    assert found == pytest.approx(min(np.linalg.norm(truth, axis=1)))


def _dense_samples_one_segment_at_a_time(path, spacing):
    """Return the points of invariants.dense_samples one segment after the other (reference)."""
    pieces = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        count = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        t = np.arange(1, count + 1)[:, None] / count
        pieces.append(a + t * (b - a))
    return np.concatenate(pieces)


@pytest.mark.parametrize('seed', range(4))
def test_dense_samples_are_those_of_one_segment_at_a_time_to_the_bit(seed):
    rng = np.random.default_rng(seed)
    for trial in range(200):
        count = int(rng.integers(1, 30))
        scale = rng.choice([1e-4, 0.01, 1.0, 5.0])
        path = np.cumsum(rng.normal(size=(count, 3)) * scale, axis=0) + rng.normal(size=3) * 10
        if trial % 5 == 0 and count > 2:
            path[2] = path[1]                   # a zero-length segment: one sample
        spacing = float(rng.choice([0.02, 0.01, 0.0137, 0.5]))
        found = invariants.dense_samples(path, spacing)
        truth = _dense_samples_one_segment_at_a_time(path, spacing)
        assert found.shape == truth.shape and np.array_equal(found, truth), (seed, trial)
