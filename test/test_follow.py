"""Tests of the follow-the-leader motion (mpemda_ros.follow) against independent truth."""

import math

from hypothesis import given, settings, strategies as st
from mpemda_ros.follow import (ArmModel, body_clearance, compute_motion, deflection_angles,
                               forward_kinematics, joint_names, joint_positions, yaw_pitch)
import numpy as np
import pytest

ARM = ArmModel()


def _rot(v, axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return (v * math.cos(ang) + np.cross(axis, v) * math.sin(ang)
            + axis * np.dot(axis, v) * (1 - math.cos(ang)))


def planar_arc(turn_deg, chord, steps, tail=3.0, straight=7.0):
    """Start, straight run to x=straight, `steps` chords turning by turn_deg, a tail."""
    pts = [np.zeros(3), np.array([straight, 0.0, 0.0])]
    ang = 0.0
    d = np.array([1.0, 0.0, 0.0])
    for _ in range(steps):
        ang += math.radians(turn_deg)
        d = np.array([math.cos(ang), math.sin(ang), 0.0])
        pts.append(pts[-1] + chord * d)
    pts.append(pts[-1] + tail * d)
    return np.array(pts)


def paper_like_path(turns=(20, -20, -20, 20, 20, -20, -20, 20, 10, -10), chord=1.3,
                    corner_deg=35.0, tilt=0.4):
    """ES-like 3D path: chords of ~1.3 turning 20 deg, then two sharp corners."""
    pts = [np.zeros(3), np.array([7.0, 0.0, 0.0])]
    d = np.array([1.0, 0.0, 0.0])
    ax = np.array([0.0, math.sin(tilt), math.cos(tilt)])
    for k, t in enumerate(turns):
        d = _rot(d, ax if k % 3 else [0.0, 1.0, 0.0], math.radians(t))
        pts.append(pts[-1] + chord * d)
    d = _rot(d, [0.0, 1.0, 0.3], math.radians(corner_deg))
    pts.append(pts[-1] + 1.0 * d)
    pts.append(pts[-1] + 1.1 * _rot(d, [0.0, 0.2, 1.0], math.radians(-corner_deg)))
    return np.array(pts)


PAPER_PATHS = [paper_like_path(), paper_like_path(turns=(20, 20, -20, -20, 15, -15),
                                                  corner_deg=50.0, tilt=1.0),
               planar_arc(26.7, 1.33, 5, tail=2.0)]


# -- independent brute-force follow-the-leader --------------------------------------------

def brute_joints(path, feed, arm=ARM, search_from=None):
    """
    Joint chain by dense sampling + bisection on the arc parameter (no quadratics).

    ``search_from``: path parameter where the search for joint 1 starts (default: the feed,
    joint 0 on the path); the end of the straight run once joint 0 has left the path.
    """
    nl = arm.num_links * arm.link_length
    pts = np.vstack([path[0] - [nl, 0, 0], path])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])

    def at(s):
        s = np.atleast_1d(s)
        return np.stack([np.interp(s, cum, pts[:, c]) for c in range(3)], -1)

    joint = path[0] + (feed - nl) * np.array([1.0, 0, 0])
    s = feed if search_from is None else search_from
    out = [joint]
    for _ in range(arm.num_links):
        grid = np.linspace(s, cum[-1], 20001)
        dist = np.linalg.norm(at(grid) - joint, axis=1)
        k = int(np.argmax(dist >= arm.link_length))
        lo, hi = grid[k - 1], grid[k]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if np.linalg.norm(at(mid)[0] - joint) < arm.link_length:
                lo = mid
            else:
                hi = mid
        s = 0.5 * (lo + hi)
        joint = at(s)[0]
        out.append(joint)
    return np.array(out)


def test_joints_match_brute_force_on_corner_path():
    path = paper_like_path()
    feeds = np.array([0.0, 3.3, 8.0, 12.71, 17.2])
    got = joint_positions(path, feeds)
    for f, g in zip(feeds, got):
        np.testing.assert_allclose(g, brute_joints(path, f), atol=1e-9)


def test_joints_match_brute_force_with_short_segments_and_joint0_off_the_path():
    """Many vertices inside every ball (skipped by arc length), and joint 0 off its rail."""
    rng = np.random.default_rng(11)
    pts, d = [np.zeros(3), np.array([1.0, 0.0, 0.0])], np.array([1.0, 0.0, 0.0])
    while len(pts) < 57:       # ~17 beyond a straight run of 1: joint 0 leaves the path
        d = _rot(d, rng.normal(size=3), math.radians(rng.uniform(0.0, 20.0)))
        pts.append(pts[-1] + rng.uniform(0.05, 0.6) * d)
    path = np.array(pts)
    motion = compute_motion(path, feed_step=0.1)
    assert motion.continuous and motion.platform_travel > motion.straight_run + 0.5
    feeds = np.linspace(0.0, motion.feed_end - 0.01, 9)   # the brute force ends the path
    got = joint_positions(path, feeds)
    run_end = ARM.num_links * ARM.link_length + motion.straight_run
    for f, g in zip(feeds, got):
        np.testing.assert_allclose(g, brute_joints(path, f, search_from=min(f, run_end)),
                                   atol=1e-9)


@st.composite
def random_path(draw):
    n = draw(st.integers(2, 7))
    pts = [np.zeros(3), np.array([7.0, 0.0, 0.0])]
    d = np.array([1.0, 0.0, 0.0])
    for _ in range(n):
        turn = draw(st.floats(-70.0, 70.0))
        axis = np.array([0.0, draw(st.floats(-1, 1)), draw(st.floats(-1, 1))])
        if np.linalg.norm(axis) > 1e-3:
            d = _rot(d, axis, math.radians(turn))
        pts.append(pts[-1] + draw(st.floats(0.3, 3.0)) * d)
    return np.array(pts)


@settings(max_examples=25, deadline=None)
@given(random_path(), st.floats(0.0, 1.0))
def test_chain_properties_random_paths(path, frac):
    """Joints at distance L, on the path, in order; Eq. 1 round trips; cos identity."""
    motion = compute_motion(path, feed_step=0.1)
    feeds = np.array([frac * motion.feed_end])
    joints = joint_positions(path, feeds)
    links = np.linalg.norm(np.diff(joints, axis=1), axis=2)
    np.testing.assert_allclose(links, ARM.link_length, atol=1e-9)
    alpha, theta = yaw_pitch(joints)
    psi = deflection_angles(joints)
    np.testing.assert_allclose(np.cos(psi), np.cos(alpha) * np.cos(theta), atol=1e-12)
    back = forward_kinematics(joints[:, 0, 0], alpha, theta, ARM.link_length, path[0])
    np.testing.assert_allclose(back, joints, atol=1e-9)
    # The whole sampled motion: tip ends on the goal, rows strictly increasing in feed.
    assert np.all(np.diff(motion.feeds) > 0)
    # (Joints may slide back along the path after turns beyond ~60 deg: not asserted.)
    if motion.continuous:
        np.testing.assert_allclose(motion.joints[-1, -1], path[-1], atol=1e-9)
    else:   # a hairpin makes some joint leap along the path
        jumps = np.diff(motion.params[:, 1:], axis=0).max()
        assert motion.tip_error > 1e-9 or jumps > 5 * 0.1


def test_hairpin_is_reported_as_discontinuous():
    path = np.array([[0.0, 0, 0], [7.0, 0, 0], [7.19536556, 0, 0.46025243],
                     [7.01618159, 0, 0.92704264]])
    motion = compute_motion(path)
    assert not motion.continuous
    smooth = compute_motion(PAPER_PATHS[0])
    assert smooth.continuous and smooth.tip_error < 1e-9


def test_straight_path_exact():
    path = np.array([[0.0, 0, 0], [7.0, 0, 0], [21.0, 0, 0]])
    motion = compute_motion(path, straight_length=7.0)
    assert motion.feed_end == pytest.approx(21.0, abs=1e-12)
    assert motion.max_psi_deg == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(motion.alpha, 0.0, atol=1e-12)
    np.testing.assert_allclose(motion.theta, 0.0, atol=1e-12)
    expect = motion.feeds[:, None] - 16.0 + 2.0 * np.arange(9)[None, :]
    np.testing.assert_allclose(motion.joints[:, :, 0], expect, atol=1e-12)
    assert motion.platform_ok is True    # joint 0 travels 5 <= 7
    assert motion.platform_travel == pytest.approx(5.0)


def test_single_corner_max_psi_is_the_corner_angle():
    """With one corner of angle beta, psi peaks at beta when a joint sits on the corner."""
    beta = math.radians(37.0)
    path = np.array([[0.0, 0, 0], [7.0, 0, 0],
                     [7.0 + 9 * math.cos(beta), 0, 9 * math.sin(beta)]])
    motion = compute_motion(path, feed_step=0.05)
    assert motion.max_psi_deg == pytest.approx(37.0, abs=1e-6)
    # Uniform sampling alone misses the kink: the events are needed.
    coarse = compute_motion(path, feed_step=0.0731, refine=False)
    assert coarse.max_psi_deg < 37.0 - 1e-3


def test_pitch_sign_and_yaw_sign_follow_eq1():
    path_up = np.array([[0.0, 0, 0], [7.0, 0, 0], [7.0, 0, 9.0]])     # 90 deg up: pitch < 0
    joints = joint_positions(path_up, [16.5])
    alpha, theta = yaw_pitch(joints)
    assert theta.min() < -0.1 and np.all(np.abs(alpha) < 1e-12)
    path_left = np.array([[0.0, 0, 0], [7.0, 0, 0], [7.0, 9.0, 0]])   # to +Y: yaw > 0
    alpha, theta = yaw_pitch(joint_positions(path_left, [16.5]))
    assert alpha.max() > 0.1 and np.all(np.abs(theta) < 1e-12)


def test_eq9_is_reproduced_for_n1_arcs():
    """Chords of length L turning by psi_max = 40 deg give max psi = Eq. 9 = 42.5 deg."""
    eq9 = 2 * (40.0 - math.degrees(math.asin(0.5 * math.sin(math.radians(40.0)))))
    for steps in (3, 6):
        motion = compute_motion(planar_arc(40.0, 2.0, steps))
        assert motion.max_psi_deg == pytest.approx(eq9, abs=1e-5)


@pytest.mark.parametrize('path', PAPER_PATHS)
def test_halving_the_feed_step_changes_max_psi_by_less_than_005_deg(path):
    ref = compute_motion(path)
    half = compute_motion(path, feed_step=0.025)
    assert abs(ref.max_psi_deg - half.max_psi_deg) < 0.05
    # Independent check: brute-force uniform sampling at 0.002 (no events, no refinement).
    dense = compute_motion(path, feed_step=0.002, refine=False)
    assert ref.max_psi_deg >= dense.max_psi_deg - 0.05
    assert ref.max_psi_deg <= dense.max_psi_deg + 0.05


def test_yaw_pitch_round_trip_from_forward_kinematics():
    rng = np.random.default_rng(3)
    alpha = rng.uniform(-1.2, 1.2, (50, 8))
    theta = rng.uniform(-1.2, 1.2, (50, 8))
    joints = forward_kinematics(rng.uniform(-5, 5, 50), alpha, theta, 2.0, [1.0, 2.0, 3.0])
    a2, t2 = yaw_pitch(joints)
    np.testing.assert_allclose(a2, alpha, atol=1e-10)
    np.testing.assert_allclose(t2, theta, atol=1e-10)
    psi = deflection_angles(joints)
    np.testing.assert_allclose(np.cos(psi), np.cos(alpha) * np.cos(theta), atol=1e-12)
    assert np.all(joints[:, 0, 1:] == [2.0, 3.0])


def test_yaw_pitch_at_theta_90_deg_round_trips():
    """A link along the previous frame's z axis (cos theta = 0 exactly): alpha = 0 there."""
    joints = np.array([[[0.0, 0, 0], [2.0, 0, 0], [2.0, 0, 2.0], [4.0, 0, 2.0], [4.0, 2.0, 2.0],
                        [4.0, 2.0, 4.0], [4.0 + 2.0 ** 0.5, 2.0, 4.0 + 2.0 ** 0.5]]])
    alpha, theta = yaw_pitch(joints)
    assert theta[0, 1] == -math.pi / 2 and alpha[0, 1] == 0.0
    back = forward_kinematics(joints[:, 0, 0], alpha, theta, 2.0, joints[0, 0])
    np.testing.assert_allclose(back, joints, atol=1e-12)


def test_yaw_pitch_round_trips_near_theta_90_deg():
    """Near gimbal lock alpha is ill-conditioned, but the angles still rebuild the arm."""
    rng = np.random.default_rng(5)
    alpha = rng.uniform(-1.2, 1.2, (200, 8))
    theta = rng.uniform(-1.2, 1.2, (200, 8))
    theta[:, 3] = math.pi / 2 - 10.0 ** rng.uniform(-12.0, -4.0, 200)
    joints = forward_kinematics(np.zeros(200), alpha, theta, 2.0)
    a2, t2 = yaw_pitch(joints)
    back = forward_kinematics(np.zeros(200), a2, t2, 2.0)
    np.testing.assert_allclose(back, joints, atol=1e-12)


def test_motion_reports_and_trajectory_fields():
    path = PAPER_PATHS[0]
    motion = compute_motion(path)
    fi, li = motion.max_psi_index
    assert motion.max_psi_deg == pytest.approx(math.degrees(motion.psi.max()))
    assert motion.psi[fi, li] == motion.psi.max()
    assert motion.max_psi_feed == motion.feeds[fi]
    np.testing.assert_array_equal(motion.max_psi_joint, motion.joints[fi, li])
    names = motion.joint_names
    assert names[:3] == ['base_feed', 'link1_yaw', 'link1_pitch'] and names[-1] == 'link8_pitch'
    assert names == joint_names(8) and len(names) == 17
    pos = motion.positions
    assert pos.shape == (len(motion.feeds), 17)
    np.testing.assert_array_equal(pos[:, 0], motion.joints[:, 0, 0])
    np.testing.assert_array_equal(pos[:, 3], motion.alpha[:, 1])
    np.testing.assert_array_equal(pos[:, 4], motion.theta[:, 1])
    np.testing.assert_allclose(motion.time_from_start(0.2), motion.feeds / 0.2)
    assert motion.feeds[0] == 0.0 and motion.feeds[-1] == motion.feed_end
    with pytest.raises(ValueError):
        motion.time_from_start(0.0)


def test_platform_ok_flags_paths_longer_than_the_straight_feed():
    short = np.array([[0.0, 0, 0], [7.0, 0, 0], [12.0, 5.0, 0]])
    assert compute_motion(short, straight_length=7.0).platform_ok
    long_path = np.array([[0.0, 0, 0], [7.0, 0, 0], [12.0, 5.0, 0], [22.0, 5.0, 0]])
    motion = compute_motion(long_path, straight_length=7.0)
    assert not motion.platform_ok and motion.platform_travel > 7.0
    np.testing.assert_allclose(motion.joints[-1, -1], long_path[-1], atol=1e-9)
    # The straight run measured on the path limits too (deflection before x = 7).
    early = np.array([[0.0, 0, 0], [3.0, 0, 0], [12.0, 5.0, 0], [18.5, 5.0, 0]])
    motion = compute_motion(early, straight_length=7.0)
    assert motion.straight_run == pytest.approx(3.0)
    assert 3.0 < motion.platform_travel < 7.0 and not motion.platform_ok


class SphereScene:
    """A fake scene with one sphere (1-Lipschitz exact distance)."""

    def __init__(self, centre, radius):
        self.centre, self.radius = np.asarray(centre, float), radius

    def distance(self, points):
        return np.maximum(np.linalg.norm(points - self.centre, axis=1) - self.radius, 0.0)


def test_body_clearance_straight_arm_closed_form():
    path = np.array([[0.0, 0, 0], [7.0, 0, 0], [20.0, 0, 0]])
    scene = SphereScene([10.3, 2.5, 0.0], 1.0)
    motion = compute_motion(path, scene=scene, spacing=0.02)
    truth = 1.5                          # the arm sweeps the X axis under the sphere
    assert motion.min_body_clearance <= truth
    assert motion.min_body_clearance >= truth - 0.01 - 0.05 - 1e-9   # h/2 + feed step


def test_body_clearance_is_a_lower_bound_of_brute_force():
    path = PAPER_PATHS[0]
    scene = SphereScene(path[6] + [0.0, 0.0, 1.6], 1.0)
    motion = compute_motion(path, scene=scene, feed_step=0.05, spacing=0.02)
    feeds = np.linspace(0.0, motion.feed_end, 1501)
    joints = joint_positions(path, feeds)
    lam = np.linspace(0, 1, 101)
    pts = joints[:, :-1, None] * (1 - lam)[:, None] + joints[:, 1:, None] * lam[:, None]
    brute = scene.distance(pts.reshape(-1, 3)).min()
    assert motion.min_body_clearance <= brute
    assert motion.min_body_clearance >= brute - 0.01 - 0.06
    # The path-only distance is larger than the body clearance here (links cut corners).
    assert body_clearance(scene, motion.joints, spacing=0.02) <= brute


def test_body_clearance_negative_inside():
    joints = np.array([[[0.0, 0, 0], [2.0, 0, 0]]])
    assert body_clearance(SphereScene([1.0, 0, 0], 0.5), joints) < 0


@pytest.mark.parametrize('bad', [np.zeros((1, 3)), np.zeros((3, 2)), [[0, 0, 0], [1, np.nan, 0]],
                                 [[0, 0, 0], [0, 0, 0]]])
def test_invalid_paths_raise(bad):
    with pytest.raises(ValueError):
        compute_motion(bad)


def test_invalid_arguments_raise():
    path = PAPER_PATHS[0]
    with pytest.raises(ValueError):
        compute_motion(path, feed_step=0.0)
    with pytest.raises(ValueError):
        joint_positions(path, [-1.0])
    with pytest.raises(ValueError):
        ArmModel(num_links=0)
    with pytest.raises(ValueError):
        ArmModel(link_length=-2.0)
    with pytest.raises(ValueError):
        forward_kinematics([0.0], np.zeros((1, 3)), np.zeros((1, 2)))
    with pytest.raises(ValueError):
        yaw_pitch(np.zeros((1, 3, 3)))        # coincident joints


def test_plot_arm_motion_writes_a_figure(tmp_path):
    pytest.importorskip('matplotlib')
    from mpemda_ros.plotting import plot_arm_motion
    path = PAPER_PATHS[0]
    motion = compute_motion(path)
    out = plot_arm_motion(motion, SphereScene(path[6] + [0.0, 0.0, 1.6], 1.0), path,
                          filename=str(tmp_path / 'arm.png'), count=4)
    assert (tmp_path / 'arm.png').stat().st_size > 10000 and out.endswith('arm.png')


def _brute_clearance(path, scene, feeds, count=401):
    joints = joint_positions(path, feeds)
    lam = np.linspace(0, 1, count)
    pts = joints[:, :-1, None] * (1 - lam)[:, None] + joints[:, 1:, None] * lam[:, None]
    return scene.distance(pts.reshape(-1, 3)).reshape(len(feeds), -1).min(axis=1)


@pytest.mark.parametrize('offset', [[0.0, 0.0, 1.6], [0.0, 1.4, 0.9]])
def test_body_clearance_within_001_of_dense_brute_force(offset):
    path = PAPER_PATHS[0]
    scene = SphereScene(path[6] + offset, 1.0)
    motion = compute_motion(path, scene=scene)
    coarse = np.linspace(0.0, motion.feed_end, 801)
    d = _brute_clearance(path, scene, coarse, 101)
    k = int(np.argmin(d))
    fine = np.linspace(coarse[max(k - 2, 0)], coarse[min(k + 2, 800)], 401)
    brute = min(d.min(), _brute_clearance(path, scene, fine).min())
    assert motion.min_body_clearance <= brute
    assert motion.min_body_clearance >= brute - 0.0105
    # The first-order (Lipschitz-only) bound and the samples-only bound are valid too.
    travel = np.c_[np.diff(motion.feeds), np.diff(motion.params[:, 1:], axis=0)]
    for kw in ({}, {'set_distance': False}):
        only = body_clearance(scene, motion.joints, joint_travel=travel, **kw)
        assert motion.min_body_clearance - 0.1 <= only <= brute


def test_body_clearance_threshold_fast_path():
    path = PAPER_PATHS[0]
    scene = SphereScene(path[6] + [0.0, 0.0, 1.6], 1.0)
    motion = compute_motion(path)
    full = body_clearance(scene, motion.joints)
    low = body_clearance(scene, motion.joints, threshold=full - 0.3)
    assert full - 0.3 <= low <= full + 1e-12
    # Above the true clearance the threshold changes nothing.
    assert body_clearance(scene, motion.joints, threshold=full + 1.0) == full
    fast = compute_motion(path, scene=scene, clearance_threshold=0.1)
    assert 0.1 <= fast.min_body_clearance <= motion_clearance_upper(path, scene, motion)


def motion_clearance_upper(path, scene, motion):
    """Smallest sampled distance over the motion samples (an upper bound of the minimum)."""
    return _brute_clearance(path, scene, motion.feeds, 101).min()


def test_body_clearance_single_frame_and_piece_bound():
    joints = np.array([[[0.0, 0, 0], [2.0, 0, 0]]])
    scene = SphereScene([1.0, 1.5, 0.0], 1.0)        # closest at the middle: 0.5
    got = body_clearance(scene, joints)
    assert 0.5 - 0.01 <= got <= 0.5
    assert 0.5 - 0.01 <= body_clearance(scene, joints, set_distance=False) <= 0.5
