"""The chord sweep (mpemda_ros.sweep) against the densely sampled follow-the-leader motion."""

import math

from mpemda_ros import follow, invariants, scene_families, sweep
from mpemda_ros.pipeline import plan
from mpemda_ros.problem import PlannerConfig, PlanningProblem
from mpemda_ros.scene import Scene, scene_from_dict, Sphere
import numpy as np
import pytest

ARM = follow.ArmModel()


def _random_path(rng: np.random.Generator, segments: int = 12, turn_deg: float = 30.0):
    """
    Return a path: the straight feed of 7 along +X, then a random walk of bounded turns.

    At most ``segments`` segments and at most 15 long beyond the feed, so that the platform
    stays on its straight feed (P_long < 7 + N L).
    """
    pts = [np.zeros(3), np.array([7.0, 0.0, 0.0])]
    heading = np.array([1.0, 0.0, 0.0])
    planned = 0.0
    while len(pts) < segments + 2 and planned < 13.0:
        axis = rng.normal(size=3)
        axis -= axis.dot(heading) * heading
        axis /= np.linalg.norm(axis)
        angle = math.radians(rng.uniform(0.0, turn_deg))
        heading = math.cos(angle) * heading + math.sin(angle) * axis
        step = rng.uniform(0.7, 2.5)
        planned += step
        pts.append(pts[-1] + step * heading)
    return np.array(pts)


def _planner_paths(scene):
    paths = []
    for variant, n in (('ES2', 1.5), ('ES3', 1.5), ('ES3', 1.0), ('VS1', 1.5), ('VS3', 2.5),
                       ('APF4', 1.5)):
        result = plan(PlanningProblem.from_scene(scene, PlannerConfig(variant=variant, n=n)))
        paths.append(result.path)
    return paths


def _brute_clearance(scene, path, feed_step=0.01, per_link=101):
    """Return the smallest distance of densely sampled link points over a dense motion."""
    motion = follow.compute_motion(path, ARM, 7.0, feed_step=feed_step)
    lam = np.linspace(0.0, 1.0, per_link)[None, None, :, None]
    a, b = motion.joints[:, :-1, None, :], motion.joints[:, 1:, None, :]
    return float(scene.distance((a + lam * (b - a)).reshape(-1, 3)).min())


def test_max_psi_matches_the_dense_motion_on_planner_paths(paper_scene):
    for path in _planner_paths(paper_scene):
        dense = follow.compute_motion(path, ARM, 7.0, feed_step=0.002)
        chords = sweep.sweep_limits(path, ARM, 7.0)
        assert chords.exact and chords.platform_ok
        assert chords.max_psi_deg == pytest.approx(dense.max_psi_deg, abs=0.01)
        assert chords.feed_end == pytest.approx(dense.feed_end, abs=1e-9)
        # Where the peak is: the joint of the dense motion's maximum (a few mm apart).
        assert np.linalg.norm(chords.max_psi_joint - dense.max_psi_joint) < 0.05


def test_max_psi_matches_the_dense_motion_on_random_paths():
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(25):
        path = _random_path(rng)
        dense = follow.compute_motion(path, ARM, 7.0, feed_step=0.002)
        chords = sweep.sweep_limits(path, ARM, 7.0)
        assert chords.exact
        worst = max(worst, abs(chords.max_psi_deg - dense.max_psi_deg))
    assert worst < 0.01


def test_body_clearance_is_a_tight_lower_bound(paper_scene):
    for path in _planner_paths(paper_scene)[:4]:
        truth = _brute_clearance(paper_scene, path)
        bound = sweep.sweep_limits(path, ARM, 7.0, scene=paper_scene).min_body_clearance
        assert bound <= truth + 1e-9
        assert bound >= truth - 0.02
        # The sampled motion's bound agrees (two independent constructions).
        motion = follow.compute_motion(path, ARM, 7.0, scene=paper_scene)
        assert bound == pytest.approx(motion.min_body_clearance, abs=0.02)


def test_body_clearance_on_random_paths_and_spheres():
    rng = np.random.default_rng(11)
    for _ in range(6):
        path = _random_path(rng, segments=8)
        centres = path[2:] + rng.normal(scale=1.5, size=(len(path) - 2, 3))
        scene = Scene(obstacles=tuple(Sphere(radius=0.5, pose=_at(c)) for c in centres),
                      walls=(), start=path[0], straight_length=7.0, goal=path[-1])
        truth = _brute_clearance(scene, path)
        bound = sweep.sweep_limits(path, ARM, 7.0, scene=scene).min_body_clearance
        assert truth - 0.02 <= bound <= truth + 1e-9


def _at(xyz):
    from mpemda_ros.scene import Pose
    return Pose.from_xyz_rpy(xyz, (0.0, 0.0, 0.0))


def test_preimages_are_every_crossing_of_a_vertex():
    rng = np.random.default_rng(3)
    path = _random_path(rng)
    ext = follow._ExtendedPath(path, ARM)
    chords = sweep._Chords(ext)
    vertex = ext.cum[1:-1]
    found = chords.preimages(vertex)
    # Brute force: where n(s) - vertex changes sign on a fine grid of s.
    s = np.linspace(0.0, ext.total - ARM.link_length, 200001)
    _, s1, _, _ = chords.heads(s)
    for target in vertex:
        f = s1 - target
        cross = np.flatnonzero((f[:-1] < 0.0) & (f[1:] >= 0.0))
        for i in cross:
            if abs(s1[i + 1] - s1[i]) > 0.01:
                continue          # a jump of n (hairpin), not a crossing
            assert np.min(np.abs(found - s[i])) < 1e-3
    _, s1_found, _, _ = chords.heads(found)
    assert np.all(np.min(np.abs(s1_found[:, None] - vertex[None, :]), axis=1) < 1e-8)


def test_fallback_when_the_platform_leaves_its_feed():
    # Longer than the feed allows, or bent before x = 7: joint 0 leaves the path, the chord
    # family does not hold, and the sweep reports the sampled motion's values.
    for path in (np.array([[0.0, 0, 0], [7.0, 0, 0], [12.0, 5.0, 0], [22.0, 5.0, 0]]),
                 np.array([[0.0, 0, 0], [3.0, 0, 0], [12.0, 5.0, 0], [18.5, 5.0, 0]])):
        chords = sweep.sweep_limits(path, ARM, 7.0)
        motion = follow.compute_motion(path, ARM, 7.0)
        assert not chords.exact and not chords.platform_ok and not motion.platform_ok
        assert chords.max_psi_deg == motion.max_psi_deg
        assert chords.platform_travel == motion.platform_travel


def test_scene_none_empty_and_invalid_input():
    path = _random_path(np.random.default_rng(1), segments=5)
    assert math.isnan(sweep.sweep_limits(path, ARM, 7.0).min_body_clearance)
    empty = Scene(obstacles=(), walls=(), start=path[0], straight_length=7.0, goal=path[-1])
    assert sweep.sweep_limits(path, ARM, 7.0, scene=empty).min_body_clearance == math.inf
    straight = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    assert sweep.sweep_limits(straight, ARM, 7.0).max_psi_deg == pytest.approx(0.0, abs=1e-5)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match='param_step'):
            sweep.sweep_limits(path, ARM, 7.0, param_step=bad)
    with pytest.raises(ValueError):
        sweep.sweep_limits(np.zeros((1, 3)), ARM, 7.0)


def test_paths_min_distance_equals_the_per_path_values(paper_scene):
    from mpemda_ros.evaluation import path_min_distance, paths_min_distance
    rng = np.random.default_rng(5)
    paths = [_random_path(rng, segments=k) for k in (1, 3, 8)] + _planner_paths(paper_scene)
    paths += [np.array([[9.0, 1.0, 0.5]]), np.empty((0, 3))]
    batched = paths_min_distance(paper_scene, paths)
    for path, value in zip(paths[:-1], batched[:-1]):
        assert value == path_min_distance(paper_scene, path)
    assert math.isnan(batched[-1])


def test_hairpin_jump_stays_on_the_safe_side():
    # The path comes back within L of itself: the motion jumps (continuous False), and the
    # chord family over the whole interval contains chords no link occupies, so the sweep
    # may only over-estimate max psi and under-estimate the clearance.
    path = np.array([[0, 0, 0], [7, 0, 0], [12, 0, 0], [12, 1.0, 0], [9, 1.0, 0]], float)
    scene = Scene(obstacles=(Sphere(radius=0.3, pose=_at((10.5, 2.5, 0.0))),), walls=(),
                  start=path[0], straight_length=7.0, goal=path[-1])
    motion = follow.compute_motion(path, ARM, 7.0, scene=scene)
    assert not motion.continuous
    chords = sweep.sweep_limits(path, ARM, 7.0, scene=scene)
    assert chords.max_psi_deg >= motion.max_psi_deg - 1e-6
    assert chords.min_body_clearance <= _brute_clearance(scene, path) + 1e-9


def test_subsample_is_a_lower_bound_of_the_full_sweep(paper_scene):
    # AUTO prunes with it: its samples are a subset of the full sweep's, so its max psi
    # can never exceed the evaluated one (else a better candidate could be pruned).
    rng = np.random.default_rng(9)
    paths = _planner_paths(paper_scene) + [_random_path(rng) for _ in range(10)]
    for path in paths:
        full = sweep.sweep_limits(path, ARM, 7.0).max_psi_deg
        for k in (2, 5, 12, 40):
            coarse = sweep.sweep_limits(path, ARM, 7.0, subsample=k)
            assert coarse.max_psi_deg <= full + 1e-12
            assert math.isnan(coarse.min_body_clearance)
    # Where the chord family does not hold: a coarse sample of exact poses.
    bent = np.array([[0.0, 0, 0], [3.0, 0, 0], [12.0, 5.0, 0], [18.5, 5.0, 0]])
    coarse = sweep.sweep_limits(bent, ARM, 7.0, subsample=12)
    assert not coarse.exact
    dense = follow.compute_motion(bent, ARM, 7.0, feed_step=0.002).max_psi_deg
    assert coarse.max_psi_deg <= dense + 0.01     # exact poses: below the true maximum
    with pytest.raises(ValueError, match='subsample'):
        sweep.sweep_limits(bent, ARM, 7.0, subsample=0)


def test_goal_feed_backward_chain_equals_the_root_finder(paper_scene):
    # The closed-form feed (the chain run backward from the goal) against Illinois on the
    # forward chain: planner paths, random paths of sharp and mild turns, and paths where
    # it must decline (hairpins, joint 0 off its rail, an arm longer than the path).
    rng = np.random.default_rng(21)
    paths = _planner_paths(paper_scene) + [_random_path(rng, turn_deg=t) for t in
                                           (5.0, 30.0, 60.0, 90.0) for _ in range(15)]
    closed = 0
    for path in paths:
        ext = follow._ExtendedPath(path, ARM)
        feed = ext.rail_feed_at_goal()
        hi = ext.path_length
        f_hi = ext.tip_param(hi) - ext.total
        assert f_hi >= 0.0
        reference = follow._feed_end(ext, 0.0, hi, -hi, f_hi)
        if feed is None:
            continue
        closed += 1
        assert abs(feed - reference) <= 1e-9, (feed, reference)
        assert abs(ext.tip_param(feed) - ext.total) <= 1e-12 * ext.total
    assert closed >= 0.9 * len(paths)
    hairpin = np.array([[0, 0, 0], [7, 0, 0], [12, 0, 0], [12, 1.0, 0], [9, 1.0, 0]], float)
    off_rail = np.array([[0.0, 0, 0], [3.0, 0, 0], [12.0, 5.0, 0], [18.5, 5.0, 0]])
    short = np.array([[0.0, 0, 0], [7.0, 0, 0], [8.0, 0.5, 0]])
    for path in (hairpin, off_rail, short):
        ext = follow._ExtendedPath(path, ARM)
        feed = ext.rail_feed_at_goal()
        if feed is not None:      # then it must be the root
            assert abs(ext.tip_param(feed) - ext.total) <= 1e-12 * max(1.0, ext.total)
    assert follow._ExtendedPath(off_rail, ARM).rail_feed_at_goal() is None


def test_straight_run_samples_do_not_change_max_psi(paper_scene):
    # Without a scene the sweep leaves out the samples whose chords lie on the straight run
    # (psi 0 there); with one (the clearance needs every chord) it keeps them: the max psi
    # of both must be the same, to the bit, on planner paths and random paths.
    rng = np.random.default_rng(4)
    paths = _planner_paths(paper_scene) + [_random_path(rng, turn_deg=t) for t in
                                           (5.0, 30.0, 60.0) for _ in range(10)]
    paths.append(np.array([[0.0, 0, 0], [7.0, 0, 0], [20.0, 0, 0]]))      # straight
    for path in paths:
        start = path[0]
        empty = Scene(obstacles=(), walls=(), start=start, straight_length=7.0,
                      goal=path[-1])
        lean = sweep.sweep_limits(path, ARM, 7.0)
        full = sweep.sweep_limits(path, ARM, 7.0, scene=empty)
        assert lean.max_psi_deg == full.max_psi_deg
        if full.max_psi_deg > 0.0:      # (a straight path has its 0 everywhere)
            assert np.array_equal(lean.max_psi_joint, full.max_psi_joint)
        assert lean.samples < full.samples or not lean.exact


def test_a_motion_whose_tip_jumps_over_the_goal_is_not_feasible():
    # Found by bench_scenes: on paper-family seed 53 ES3 n = 1.2 reaches the goal and meets
    # the three constraints of Eq. 8, but its motion jumps over the goal (the tip parameter
    # leaps from before to beyond it within one feed step), so no motion ends on it and
    # invariants.check_plan rejected the path. The independent truth: the sampled motion
    # of follow.compute_motion ends 0.1 m from the goal.
    scene = scene_from_dict(scene_families.generate('paper', 53))
    config = PlannerConfig.from_flat(variant='ES3', n=1.2, fallback=False)
    problem = PlanningProblem.from_scene(scene, config)
    result = plan(problem)
    motion = follow.compute_motion(result.path, ARM, problem.straight_length)
    assert motion.tip_error > 0.05 and not motion.continuous
    chords = sweep.sweep_limits(result.path, ARM, problem.straight_length)
    assert chords.tip_error > 0.05
    assert result.status.value == 'LIMIT_VIOLATED'
    assert 'the tip jumps past it' in result.reason
    assert not result.metrics.feasible and result.metrics.J == 0.0
    # The node's fallback finds a path whose motion does end on the goal.
    rescued = plan(PlanningProblem.from_scene(scene, config.replace(fallback=True,
                                                                    time_budget=600.0)))
    assert rescued.succeeded
    motion = follow.compute_motion(rescued.path, ARM, problem.straight_length)
    assert invariants.check_plan(problem, rescued, motion) == []
    assert sweep.sweep_limits(rescued.path, ARM, 7.0).tip_error <= follow.TIP_TOLERANCE


def test_tip_error_of_the_sweep_is_zero_where_the_motion_ends_on_the_goal(paper_scene):
    for path in _planner_paths(paper_scene):
        chords = sweep.sweep_limits(path, ARM, 7.0)
        motion = follow.compute_motion(path, ARM, 7.0)
        assert motion.tip_error <= follow.TIP_TOLERANCE
        assert chords.tip_error <= follow.TIP_TOLERANCE
