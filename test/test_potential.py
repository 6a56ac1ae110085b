"""Eq. 7 (distance -> potential) and d_aim, against the printed sections."""

import math

from hypothesis import given, settings, strategies as st
from mpemda_ros.planners.mpemda.field import D_OBS_CAP, energy_rows, PotentialField
from mpemda_ros.potential import aim_distance, distance_potential, total_potential
from mpemda_ros.resources import default_scene_path
from mpemda_ros.scene import load_scene, Scene
import numpy as np
import pytest


def printed_eq7(d):
    """Eq. 7 exactly as printed, one scalar at a time (independent of the vectorized code)."""
    if d > 2.5:
        return d
    if d > 0.8:
        return -18811.0 * math.exp(-9.0 * d) + d
    if d > 0.1:
        return -276.0 * d ** 3 + 456.0 * d ** 2 - 83.0 * d - 96.0
    return -100.0


@given(st.floats(min_value=0.0, max_value=50.0, allow_nan=False))
@settings(max_examples=300, deadline=None)
def test_paper_join_matches_printed_sections(d):
    assert distance_potential(np.array([d]))[0] == pytest.approx(printed_eq7(d), abs=1e-9)


def test_joins_and_jump_values():
    # Continuous joins at 0.1 and 2.5 (to the printed rounding), a jump at 0.8.
    eps = 1e-9
    f = distance_potential
    assert f(np.array([0.1 + eps]))[0] == pytest.approx(-100.016, abs=1e-3)
    assert f(np.array([2.5]))[0] == pytest.approx(2.5, abs=1e-5)
    assert f(np.array([0.8]))[0] == pytest.approx(-11.872, abs=1e-9)
    assert f(np.array([0.8 + eps]))[0] == pytest.approx(-13.244, abs=1e-3)


def test_continuous_join_removes_the_jump_and_is_monotone():
    # The printed cubic itself dips by 2e-5 just above 0.1 (slope -0.08 at 0.1): start above.
    d = np.linspace(0.104, 3.0, 20001)
    f = distance_potential(d, join='continuous')
    assert np.all(np.diff(f) > 0.0)
    left = distance_potential(np.array([0.8]), join='continuous')[0]
    right = distance_potential(np.array([0.8 + 1e-12]), join='continuous')[0]
    assert left == pytest.approx(right, abs=1e-6)
    # Outside the cubic section the two joins agree.
    outside = np.concatenate([np.linspace(0, 0.1, 11), np.linspace(0.81, 5, 50)])
    assert np.array_equal(distance_potential(outside, 'paper'),
                          distance_potential(outside, 'continuous'))


def test_paper_join_is_not_monotone_at_0_8():
    f = distance_potential(np.array([0.8, 0.8001]))
    assert f[1] < f[0]


def test_aim_distance_forms():
    points = np.array([[20.0, 0.0, 0.0], [17.0, 4.0, 0.0], [20.0, 0.0, -2.0]])
    goal = np.array([20.0, 0.0, 0.0])
    assert np.allclose(aim_distance(points, goal, 'squared'), [0.0, 25.0, 4.0])
    assert np.allclose(aim_distance(points, goal, 'euclidean'), [0.0, 5.0, 2.0])
    with pytest.raises(ValueError):
        aim_distance(points, goal, 'manhattan')
    with pytest.raises(ValueError):
        distance_potential(np.array([1.0]), join='smooth')


def test_total_potential_is_low_near_target_high_near_obstacles():
    # Section II.D: E small near the target, large near obstacles.
    e = total_potential(np.array([0.0, 10.0, 10.0]), np.array([5.0, 5.0, 0.05]))
    assert e[0] < e[1] < e[2]
    assert e[2] == pytest.approx(10.0 + 100.0)


def test_potential_field_is_eq7_of_the_scene_distances():
    """E of the planner's field, point by point with the printed Eq. 7 (paper join)."""
    scene = load_scene(default_scene_path())
    rng = np.random.default_rng(11)
    points = rng.uniform([0.0, -4.0, -3.0], [22.0, 6.0, 4.0], (4, 30, 3))
    target = np.array([20.0, 0.0, 0.0])
    d_obs = scene.distance(points.reshape(-1, 3))
    for form, power in (('squared', 2), ('euclidean', 1)):
        energy, distance = PotentialField(scene, target, form).evaluate(points)
        assert energy.shape == distance.shape == points.shape[:2]
        assert np.array_equal(distance.ravel(), d_obs)
        truth = [printed_eq7(np.linalg.norm(p - target) ** power) - printed_eq7(d)
                 for p, d in zip(points.reshape(-1, 3), d_obs)]
        np.testing.assert_allclose(energy.ravel(), truth, rtol=0.0, atol=1e-9)


def test_field_rows_take_their_own_targets_and_cap_empty_distances():
    scene = load_scene(default_scene_path())
    rng = np.random.default_rng(12)
    points = rng.uniform([0.0, -4.0, -3.0], [22.0, 6.0, 4.0], (3, 25, 3))
    targets = rng.uniform([15.0, -2.0, -1.0], [22.0, 2.0, 1.0], (3, 3))
    energy, d_obs = energy_rows(scene, points, targets, 'squared', 'paper')
    for row, target in enumerate(targets):
        alone = PotentialField(scene, target).evaluate(points[row])
        assert np.array_equal(energy[row], alone[0]) and np.array_equal(d_obs[row], alone[1])
    # No obstacles and no walls: d_obs is inf, E stays finite (f(d) = d beyond 2.5).
    empty = Scene(obstacles=(), walls=(), start=np.zeros(3), straight_length=7.0,
                  goal=np.array([20.0, 0.0, 0.0]))
    energy, d_obs = PotentialField(empty, np.array([20.0, 0.0, 0.0])).evaluate(points[0])
    assert np.isinf(d_obs).all()
    d_aim = np.sum((points[0] - [20.0, 0.0, 0.0]) ** 2, axis=1)
    np.testing.assert_allclose(energy, [printed_eq7(d) - D_OBS_CAP for d in d_aim], atol=1e-9)
