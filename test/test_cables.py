"""Tests of the cable model (mpemda_ros.cables) against closed forms and world geometry."""

import json
import math

from hypothesis import given, settings, strategies as st
from mpemda_ros.cables import (cable_lengths, CableModel, joint_angles_from_displacements,
                               joint_contributions, motion_to_dict, slider_displacements)
from mpemda_ros.follow import compute_motion
import numpy as np
import pytest

MODEL = CableModel()
LIMIT = math.radians(42.5)


def rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def ry(t):
    return np.array([[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]])


def test_straight_arm_gives_zero_displacement_and_straight_lengths():
    zero = np.zeros((4, 8))
    np.testing.assert_allclose(slider_displacements(zero, zero), 0.0, atol=1e-15)
    lengths = cable_lengths(zero[0], zero[0], MODEL, 2.0)
    assert lengths.shape == (8, 3)
    np.testing.assert_allclose(lengths[:, 0], 2.0 * np.arange(8) + 0.2)


def test_hole_angles_default_stagger():
    phi = MODEL.angles(8)
    assert phi.shape == (8, 3)
    all_holes = np.sort(np.mod(phi.ravel(), 2 * math.pi))
    np.testing.assert_allclose(np.diff(all_holes), 2 * math.pi / 24)   # 24 distinct holes
    assert CableModel(stagger=0.0).angles(2)[1, 0] == 0.0


@pytest.mark.parametrize('joint', [1, 3, 8])
def test_single_joint_bend_matches_closed_form(joint):
    rng = np.random.default_rng(joint)
    a, t = rng.uniform(-LIMIT, LIMIT, 2)
    alpha = np.zeros(8)
    theta = np.zeros(8)
    alpha[joint - 1], theta[joint - 1] = a, t
    disp = slider_displacements(alpha, theta, MODEL)
    r, d = MODEL.radius, MODEL.disc_offset
    for link in range(1, 9):
        for k in range(3):
            phi = 2 * math.pi * k / 3 + (link - 1) * 2 * math.pi / 24
            if link < joint:
                expect = 0.0          # the cable ends before the bent joint
            else:
                after = np.array([d, r * math.cos(phi), r * math.sin(phi)])
                before = np.array([-d, r * math.cos(phi), r * math.sin(phi)])
                expect = 2 * d - np.linalg.norm(rz(a) @ ry(t) @ after - before)
            assert disp[link - 1, k] == pytest.approx(expect, abs=1e-14)


def test_pure_yaw_and_pitch_half_angle_closed_forms():
    """|Rz(a)(d, rc, rs) - (-d, rc, rs)| = 2 (d cos(a/2) - r c sin(a/2)) (derived by hand)."""
    r, d = MODEL.radius, MODEL.disc_offset
    phi = MODEL.angles(1)[0]
    for a in (-0.7, 0.2, 0.74):
        disp = slider_displacements([a], [0.0], MODEL)[0]
        np.testing.assert_allclose(disp, 2 * d - 2 * (d * math.cos(a / 2)
                                                      - r * np.cos(phi) * math.sin(a / 2)))
        disp = slider_displacements([0.0], [a], MODEL)[0]
        np.testing.assert_allclose(disp, 2 * d - 2 * (d * math.cos(a / 2)
                                                      + r * np.sin(phi) * math.sin(a / 2)))
    # Inside of a yaw bend (+Y side, phi = 0) is pulled in; top of a pitch-down bend pays out.
    assert slider_displacements([0.3], [0.0], MODEL)[0, 0] > 0
    assert slider_displacements([0.0], [0.3], CableModel(per_link=4))[0, 1] < 0   # phi = 90


@pytest.mark.parametrize('eps', [1e-2, 1e-3])
def test_small_bends_agree_with_linearized_model(eps):
    """Displacements ~ -r w.(h x e_x) summed over crossed joints, relative error O(angle)."""
    rng = np.random.default_rng(7)
    direction = rng.normal(size=(2, 8))
    alpha, theta = eps * direction
    disp = slider_displacements(alpha, theta, MODEL)
    phi = MODEL.angles(8)
    r = MODEL.radius
    lin = np.zeros((8, 3))
    for i in range(8):
        for k in range(3):
            h = np.array([0.0, math.cos(phi[i, k]), math.sin(phi[i, k])])
            normal = np.cross(h, [1.0, 0.0, 0.0])          # axis normal to the hole direction
            for j in range(i + 1):
                w = np.array([0.0, theta[j], alpha[j]])     # rotation vector of Rz Ry, 1st order
                lin[i, k] += -r * np.dot(w, normal)
    err = np.abs(disp - lin).max() / np.abs(lin).max()
    assert err < 3 * eps


def _world_cable_length(alpha, theta, link, k, model, link_length):
    """Cable polyline in world coordinates from Eq. 1 frames, platform disc to the anchor."""
    r, d = model.radius, model.disc_offset
    phi = model.angles(len(alpha))[link - 1, k]
    hole = np.array([r * math.cos(phi), r * math.sin(phi)])
    rot = np.eye(3)
    origin = np.zeros(3)
    points = [origin + rot @ np.array([-d, *hole])]           # platform disc
    for j in range(link):
        rot = rot @ rz(alpha[j]) @ ry(theta[j])
        points.append(origin + rot @ np.array([d, *hole]))     # after joint j+1
        if j + 1 < link:
            points.append(origin + rot @ np.array([link_length - d, *hole]))
        origin = origin + rot @ np.array([link_length, 0.0, 0.0])
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def test_absolute_lengths_match_world_routing():
    rng = np.random.default_rng(11)
    alpha, theta = rng.uniform(-LIMIT, LIMIT, (2, 8))
    lengths = cable_lengths(alpha, theta, MODEL, 2.0)
    for link in (1, 4, 8):
        for k in range(3):
            assert lengths[link - 1, k] == pytest.approx(
                _world_cable_length(alpha, theta, link, k, MODEL, 2.0), abs=1e-12)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.sampled_from([3, 4]))
def test_inverse_round_trip(seed, per_link):
    rng = np.random.default_rng(seed)
    model = CableModel(per_link=per_link, radius=0.15, disc_offset=0.1)
    alpha, theta = rng.uniform(-LIMIT, LIMIT, (2, 8))
    disp = slider_displacements(alpha, theta, model)
    a2, t2 = joint_angles_from_displacements(disp, model)
    assert np.abs(a2 - alpha).max() < 1e-6 and np.abs(t2 - theta).max() < 1e-6


def test_inverse_rejects_inconsistent_data_and_too_few_cables():
    with pytest.raises(ValueError):
        joint_angles_from_displacements(np.full((8, 3), 0.5), MODEL)     # longer than 2d
    with pytest.raises(ValueError):
        joint_angles_from_displacements(np.zeros((8, 2)), CableModel(per_link=2))
    with pytest.raises(ValueError):
        joint_angles_from_displacements(np.zeros((8, 4)), MODEL)


def test_vectorized_over_setpoints():
    rng = np.random.default_rng(5)
    alpha, theta = rng.uniform(-LIMIT, LIMIT, (2, 6, 8))
    disp = slider_displacements(alpha, theta, MODEL)
    assert disp.shape == (6, 8, 3)
    np.testing.assert_allclose(disp[4], slider_displacements(alpha[4], theta[4], MODEL))


def test_invalid_models_and_angles():
    with pytest.raises(ValueError):
        CableModel(per_link=0)
    with pytest.raises(ValueError):
        CableModel(radius=-1.0)
    with pytest.raises(ValueError):
        CableModel(disc_offset=float('nan'))
    with pytest.raises(ValueError):
        slider_displacements(np.zeros(8), np.zeros(7))
    with pytest.raises(ValueError):
        slider_displacements([np.inf], [0.0])
    with pytest.raises(ValueError):
        cable_lengths(np.zeros(8), np.zeros(8), MODEL, link_length=0.15)


def test_motion_to_dict_keys_shapes_and_json():
    path = np.array([[0.0, 0, 0], [7.0, 0, 0], [10.0, 2.0, 1.0], [14.0, 2.0, 0.5]])
    motion = compute_motion(path)
    data = motion_to_dict(motion, MODEL, feed_speed=0.5)
    assert set(data) == {'joint_names', 'positions', 'time_from_start', 'joint_points',
                         'cable_displacements', 'max_psi_deg', 'min_body_clearance'}
    nf = len(motion.feeds)
    assert len(data['positions']) == nf and len(data['positions'][0]) == 17
    assert np.array(data['joint_points']).shape == (nf, 9, 3)
    assert np.array(data['cable_displacements']).shape == (nf, 8, 3)
    np.testing.assert_allclose(data['time_from_start'], motion.feeds / 0.5)
    assert data['min_body_clearance'] is None and data['max_psi_deg'] == motion.max_psi_deg
    json.dumps(data, allow_nan=False)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_closed_form_contributions_match_rotated_holes(seed):
    # slider_displacements uses a closed form; the truth here rotates every hole with
    # Rz(alpha) Ry(theta) (joint_contributions) and sums the crossed joints one by one.
    rng = np.random.default_rng(seed)
    model = CableModel(per_link=4, radius=0.12, disc_offset=0.08)
    alpha, theta = rng.uniform(-1.2, 1.2, (2, 5, 6))
    phi = model.angles(6)
    disp = slider_displacements(alpha, theta, model)
    for f in range(5):
        for link in range(6):
            expect = sum(joint_contributions(alpha[f, j], theta[f, j], phi[link], model)
                         for j in range(link + 1))
            np.testing.assert_allclose(disp[f, link], expect, atol=1e-14)
