"""
The node's execution state machine (mpemda_ros.node.execution) on a virtual clock, no DDS.

Truths: the follow-the-leader chain computed directly (follow.joint_positions), brute-force
distances of the streamed poses to the obstacles, the feed speed and the setpoint rate.
"""

import math

from mpemda_ros import follow
from mpemda_ros import scene as scene_mod
from mpemda_ros.node import execution as ex
from mpemda_ros.problem import cut_path
import numpy as np
import pytest

ARM = follow.ArmModel(num_links=8, link_length=2.0)
STRAIGHT = 7.0
RATE = 20.0
PATH_A = np.array([[0, 0, 0], [7, 0, 0], [10, 1.5, 0], [14, 2.5, 1.0], [20, 0, 0]], float)


def motion_of(path):
    return follow.compute_motion(path, ARM, STRAIGHT, feed_step=0.02)


MOTION_A = motion_of(PATH_A)


def config(**changes):
    values = {'feed_speed': 0.5, 'setpoint_rate': RATE, 'stopping': 0.75, 'start_x': 0.0,
              'arm_length': ARM.arm_length}
    values.update(changes)
    return ex.ExecutionConfig(**values)


def scene(*obstacles):
    return scene_mod.Scene(obstacles=tuple(obstacles), walls=(), start=np.zeros(3),
                           straight_length=STRAIGHT, goal=np.array([20.0, 0, 0]))


def sphere(xyz, radius, name='blob'):
    return scene_mod.Sphere(radius=radius, pose=scene_mod.Pose.from_xyz_rpy(xyz, [0, 0, 0]),
                            name=name)


def started(motion=MOTION_A, path=PATH_A, limit=0.6 - ex.LIMIT_TOLERANCE, **changes):
    machine = ex.Execution(config(**changes))
    assert machine.accept('A', motion, path, limit, math.inf, 0.0) == ''
    return machine


def run(machine, t0, seconds, the_scene=None, key=0):
    """Tick at RATE from t0 for ``seconds``; return (end time, [setpoints])."""
    out = []
    ticks = int(round(seconds * RATE))
    for k in range(1, ticks + 1):
        out.append(machine.tick(t0 + k / RATE, the_scene, key))
    return t0 + ticks / RATE, out


def pose(setpoint):
    return np.asarray(setpoint.motion.joints[setpoint.index])


def body_distance(the_scene, joints, samples=200):
    t = np.linspace(0, 1, samples)[:, None, None]
    points = (joints[:-1][None] * (1 - t) + joints[1:][None] * t).reshape(-1, 3)
    return float(np.min(the_scene.distance(points)))


def detour(path, arc):
    """Return a path that keeps ``path`` up to ``arc`` and then turns elsewhere."""
    rows = cut_path(path, arc, STRAIGHT)
    if rows is None:                       # a tip on the straight feed: a new path
        rows = path[1:2]
    junction = rows[-1]
    tail = np.array([junction + [3.0, -2.0, -1.0], [21.0, -1.0, 0.0]])
    return np.vstack([path[:1], rows if arc <= STRAIGHT else np.vstack([path[1:2], rows]),
                      tail])


# ---------------------------------------------------------------------- geometry helpers
def test_frame_index_is_the_last_sample_not_after_the_value():
    rng = np.random.default_rng(1)
    samples = np.sort(rng.uniform(0, 10, 50))
    for value in np.concatenate([rng.uniform(-1, 11, 200), samples]):
        before = np.flatnonzero(samples <= value)
        assert ex.frame_index(samples, value) == (before[-1] if len(before) else 0)


def test_tip_arc_is_the_arc_of_the_tip_and_feed_at_tip_arc_inverts_it():
    # On the straight feed the tip's arc is the feed (the arm starts with the tip on the
    # start point); everywhere it is the arc length of the tip's position along the path.
    arcs = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(PATH_A, axis=0), axis=1))])
    for feed in np.linspace(0, MOTION_A.feed_end, 37):
        arc = ex.tip_arc(MOTION_A, feed)
        if feed <= STRAIGHT:
            assert arc == pytest.approx(feed, abs=1e-6)
        tip = follow.joint_positions(PATH_A, [feed], ARM)[0, -1]
        k = min(int(np.searchsorted(arcs, arc)), len(PATH_A) - 1)
        on_path = PATH_A[k - 1] + (arc - arcs[k - 1]) / (arcs[k] - arcs[k - 1]) * (
            PATH_A[k] - PATH_A[k - 1])
        assert np.linalg.norm(on_path - tip) < 1e-3
        assert ex.tip_arc(MOTION_A, ex.feed_at_tip_arc(MOTION_A, arc)) == \
            pytest.approx(arc, abs=1e-9)
    assert ex.tip_arc(MOTION_A, MOTION_A.feed_end) == pytest.approx(arcs[-1], abs=1e-6)


def test_path_from_and_cut_path_split_the_path_at_the_arc():
    length = float(np.sum(np.linalg.norm(np.diff(PATH_A, axis=0), axis=1)))
    for arc in (7.5, 9.0, 12.3, 19.0):
        ahead = ex.path_from(PATH_A, arc)
        behind = np.vstack([PATH_A[:2], cut_path(PATH_A, arc, STRAIGHT)])
        assert np.allclose(ahead[0], behind[-1])
        parts = [np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)) for p in (behind, ahead)]
        assert parts[0] == pytest.approx(arc) and sum(parts) == pytest.approx(length)
    assert ex.path_from(PATH_A, 0.0) is not None and np.array_equal(
        ex.path_from(PATH_A, 0.0), PATH_A)


# ---------------------------------------------------------------------- open loop
def test_open_loop_feeds_at_feed_speed_to_the_end_and_holds_the_last_pose():
    machine = started()
    assert machine.state == ex.MOVING
    t, points = run(machine, 0.0, 10.0)
    feeds = np.array([p.feed for p in points])
    assert feeds[-1] == pytest.approx(5.0, abs=1e-9)          # 0.5 m/s for 10 s
    assert np.all(np.diff(feeds) <= 0.5 / RATE + 1e-12) and np.all(np.diff(feeds) > 0)
    t, points = run(machine, t, MOTION_A.feed_end / 0.5)
    assert machine.state == ex.DONE and machine.feed == MOTION_A.feed_end
    assert points[-1].index == len(MOTION_A.feeds) - 1
    values = machine.values()
    assert values['execution'] == 'done'
    assert values['feed'] == pytest.approx(MOTION_A.base_x[-1], abs=1e-9)


def test_a_late_tick_never_jumps_more_than_one_step():
    machine = started()
    before = machine.tick(1.0).feed
    after = machine.tick(3.0).feed                           # the executor stalled 2 s
    assert after - before == pytest.approx(0.5 / RATE)


def test_hold_and_resume_stop_and_restart_where_the_arm_is():
    machine = started()
    t, _ = run(machine, 0.0, 4.0)
    assert machine.hold(t)[0] and machine.state == ex.HOLDING
    held = machine.feed
    t, points = run(machine, t, 3.0)
    assert all(p.feed == held for p in points)
    assert machine.values()['execution_reason'] == 'held by ~/hold'
    ok, _ = machine.resume(t)
    assert ok and machine.state == ex.MOVING
    t, points = run(machine, t, 2.0)
    assert points[0].feed - held == pytest.approx(0.5 / RATE)
    assert machine.feed == pytest.approx(held + 1.0, abs=1e-9)


def test_auto_start_false_waits_for_resume():
    machine = ex.Execution(config(auto_start=False))
    assert machine.resume(0.0) == (False, 'no motion')
    machine.accept('A', MOTION_A, PATH_A, 0.6, math.inf, 0.0)
    assert machine.state == ex.IDLE
    t, points = run(machine, 0.0, 2.0)
    assert all(p.feed == 0.0 for p in points)
    assert machine.resume(t)[0] and machine.state == ex.MOVING
    run(machine, t, 1.0)
    assert machine.feed == pytest.approx(0.5)


def test_trajectory_starts_at_the_current_state():
    machine = started()
    positions, times = machine.trajectory()
    # At the initial pose: the whole motion, timed from its start, exactly as before.
    assert np.array_equal(positions, MOTION_A.positions)
    assert np.array_equal(times, MOTION_A.time_from_start(0.5))
    t, _ = run(machine, 0.0, 13.3)
    positions, times = machine.trajectory()
    i = ex.frame_index(MOTION_A.feeds, machine.feed)
    assert np.array_equal(positions, MOTION_A.positions[i:])
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    assert times[-1] == pytest.approx((MOTION_A.feed_end - machine.feed) / 0.5)


# ---------------------------------------------------------------------- continuity
@pytest.mark.parametrize('junction_arc, switch_after', [
    (9.0, 3.0), (9.0, 15.0), (12.0, 20.5), (16.5, 27.0), (7.0, 8.0)])
def test_a_replan_continues_the_stream_without_a_jump(junction_arc, switch_after):
    # The new path keeps the old one up to the junction; the plan is accepted while the
    # tip is still on that prefix. The stream then moves on along the new motion, and no
    # joint moves between two setpoints more than the chain moves over one feed step
    # (plus the motion's sampling), across the replan.
    path_b = detour(PATH_A, junction_arc)
    motion_b = motion_of(path_b)
    switch = ex.feed_at_tip_arc(MOTION_A, junction_arc)
    machine = started()
    t, before = run(machine, 0.0, switch_after)
    assert machine.feed <= switch
    assert machine.accept('B', motion_b, path_b, 0.6, switch, t) == ''
    t, after = run(machine, t, (motion_b.feed_end - machine.feed) / 0.5 + 1.0)
    assert machine.state == ex.DONE and after[-1].motion is motion_b
    stream = before + after
    feeds = np.array([p.feed for p in stream])
    step = 0.5 / RATE
    assert np.all(np.abs(np.diff(feeds)) <= step + 1e-12)
    # The old frames streamed were poses of the new chain too (the prefix is common).
    for p in before[-5:]:
        chain = follow.joint_positions(path_b, [p.motion.feeds[p.index]], ARM)[0]
        assert np.allclose(pose(p), chain, atol=1e-9)
    # The bound, by brute force on the new path's chain.
    gap = max(np.max(np.diff(MOTION_A.feeds)), np.max(np.diff(motion_b.feeds)))
    dense = np.arange(0.0, motion_b.feed_end, 0.005)
    chain = follow.joint_positions(path_b, dense, ARM)
    width = int(math.ceil((step + 2 * gap) / 0.005))
    bound = max(np.max(np.linalg.norm(chain[k:] - chain[:-k], axis=2))
                for k in range(1, width + 1))
    moves = [np.max(np.linalg.norm(pose(b) - pose(a), axis=1))
             for a, b in zip(stream[:-1], stream[1:])]
    assert max(moves) <= bound + 1e-9


def test_a_plan_behind_the_tip_is_refused_on_hold_and_retracted_to_on_retract():
    path_b = detour(PATH_A, 9.0)
    motion_b = motion_of(path_b)
    switch = ex.feed_at_tip_arc(MOTION_A, 9.0)
    machine = started()
    t, _ = run(machine, 0.0, 2 * (switch + 1.0))              # 1 m of feed beyond it
    assert machine.reserve(switch).startswith('the new plan continues at feed')
    assert machine.accept('B', motion_b, path_b, 0.6, switch, t) != ''
    assert machine.motion is MOTION_A
    machine = started(on_blocked='retract')
    t, before = run(machine, 0.0, 2 * (switch + 1.0))
    assert machine.reserve(switch) == ''
    assert machine.accept('B', motion_b, path_b, 0.6, switch, t) == ''
    assert machine.state == ex.RETRACTING and machine.motion is MOTION_A
    positions, times = machine.trajectory()
    assert np.all(np.diff(positions[:10, 0]) < 0) and times[0] == 0.0
    assert np.all(np.diff(times) >= 0)
    t, after = run(machine, t, 4.0)
    feeds = np.array([p.feed for p in before + after])
    assert np.all(np.abs(np.diff(feeds)) <= 0.5 / RATE + 1e-12)
    assert min(feeds[len(before):]) == pytest.approx(switch)
    assert machine.state == ex.MOVING and machine.motion is motion_b
    # 1 m back, then forward for the rest of the 4 s (less the tick of the switch).
    assert machine.feed == pytest.approx(switch + 1.0 - 0.5 / RATE, abs=1e-6)


def test_reserve_keeps_the_arm_behind_the_switch_feed():
    machine = started()
    assert machine.reserve(3.0) == ''
    run(machine, 0.0, 10.0)
    assert machine.feed == pytest.approx(3.0)
    machine.release()
    run(machine, 10.0, 1.0)
    assert machine.feed == pytest.approx(3.5)


def test_continuation_asks_for_the_tip_after_the_stopping_distance():
    machine = started()
    assert machine.continuation().earliest_arc == pytest.approx(0.75, abs=1e-6)
    run(machine, 0.0, 24.0)
    cont = machine.continuation()
    assert cont.feed == pytest.approx(12.0)
    assert cont.earliest_arc == pytest.approx(ex.tip_arc(MOTION_A, 12.75))
    machine.hold(24.0)
    assert machine.continuation().earliest_arc == pytest.approx(ex.tip_arc(MOTION_A, 12.0))


# ---------------------------------------------------------------------- the guard
def test_the_guard_holds_before_the_arm_comes_within_the_clearance_and_resumes():
    limit = 0.6 - ex.LIMIT_TOLERANCE
    machine = started(limit=limit)
    empty = scene()
    t, _ = run(machine, 0.0, 6.0, empty, 0)
    blob = scene(sphere([17.0, 1.0, 0.0], 0.8))
    t, points = run(machine, t, 60.0, blob, 1)
    assert machine.state == ex.HOLDING and machine.guard_blocked()
    level, message = machine.status()
    assert level == 'ERROR' and message.startswith('holding: the motion ahead brings link')
    assert 'blob' in message
    assert min(body_distance(blob, pose(p)) for p in points) >= limit
    # Without the guard the arm would have come within the clearance.
    assert min(body_distance(blob, MOTION_A.joints[i])
               for i in range(len(MOTION_A.feeds))) < limit
    held = machine.feed
    t, points = run(machine, t, 2.0, blob, 1)
    assert all(p.feed == held for p in points)
    t, points = run(machine, t, 40.0, empty, 2)       # the obstacle left
    assert machine.state == ex.DONE and not machine.blocked()


def test_an_obstacle_on_the_body_is_named_and_held_or_retracted_from():
    limit = 0.6 - ex.LIMIT_TOLERANCE
    for on_blocked in ex.ON_BLOCKED:
        machine = started(limit=limit, on_blocked=on_blocked)
        t, _ = run(machine, 0.0, 20.0, scene(), 0)          # feed 10: the body on x 0..7+
        here = pose(machine.tick(t, scene(), 0))
        blob = scene(sphere(here[6] + [0.0, 0.0, 0.3], 0.2, name='hand'))
        t, points = run(machine, t, 0.1, blob, 1)
        reason = machine.reason()
        assert reason.startswith('obstacle hand reaches link')
        if on_blocked == 'hold':
            assert machine.state == ex.HOLDING
            assert points[-1].feed == pytest.approx(10.0, abs=0.03)
            continue
        assert machine.state == ex.RETRACTING
        t, points = run(machine, t, 30.0, blob, 1)
        feeds = np.array([p.feed for p in points])
        assert np.all(np.diff(feeds) <= 1e-12) and feeds[-1] < 9.0
        assert np.all(np.diff(feeds) >= -0.5 / RATE - 1e-12)
        # Retracted until clear, and no further.
        assert body_distance(blob, pose(points[-1])) >= limit - 0.05
        assert body_distance(blob, MOTION_A.joints[ex.frame_index(
            MOTION_A.feeds, feeds[-1] + 0.1)]) < limit
        assert machine.state == ex.HOLDING


def test_the_guard_reuses_a_check_until_the_window_leaves_it_or_the_scene_changes():
    calls = []
    original = ex.window_clearance

    def counting(*args):
        calls.append(args[2:])
        return original(*args)

    ex.window_clearance = counting
    try:
        machine = started()
        the_scene = scene(sphere([10.0, 6.0, 0.0], 0.5))
        run(machine, 0.0, 1.0, the_scene, 0)
        assert len(calls) == 1
        run(machine, 1.0, 1.0, the_scene, 1)
        assert len(calls) == 2
    finally:
        ex.window_clearance = original


# ---------------------------------------------------------------------- closed loop
def test_closed_loop_follows_the_feedback_and_holds_when_it_is_stale():
    machine = started(closed_loop=True, feedback_timeout=0.5)
    t, points = run(machine, 0.0, 1.0)
    assert machine.state == ex.HOLDING and machine.reason().startswith('no feedback')
    assert points == [None] * len(points)                    # nothing commanded yet
    assert machine.status() == ('ERROR', 'holding: ' + machine.reason())
    arm_feed = 4.0                                            # the arm is elsewhere
    for k in range(40):                                       # an arm that follows
        t += 1 / RATE
        machine.feedback(machine.config.base_feed(arm_feed), t)
        p = machine.tick(t)
        if k == 0:
            # From where the arm is, one step ahead.
            assert p.feed == pytest.approx(arm_feed + 0.5 / RATE)
        arm_feed = p.feed
    assert machine.state == ex.MOVING
    assert machine.current_feed() == pytest.approx(4.0 + 39 * 0.5 / RATE)
    assert machine.values()['feed'] == pytest.approx(machine.config.base_feed(
        machine.current_feed()))
    t, points = run(machine, t, 1.0)                          # the feedback stops
    assert machine.state == ex.HOLDING and machine.reason().startswith('feedback stale')
    assert machine.status()[0] == 'ERROR'
    assert points[-1].feed == points[len(points) // 2 + 1].feed


def test_the_guard_with_its_cache_streams_what_it_streams_rechecking_every_tick():
    # The cache of checked windows is an optimization: a guard told that the scene changes
    # at every tick (it checks every window afresh) streams the same feeds and states.
    scenario = [(6.0, scene()), (30.0, scene(sphere([17.0, 1.0, 0.0], 0.8))),
                (3.0, scene(sphere([17.0, 1.0, 0.0], 0.8), sphere([9.0, -3.0, 0.0], 2.0))),
                (40.0, scene())]
    streams = []
    for fresh in (False, True):
        machine = started()
        t, stream, key = 0.0, [], 0
        for seconds, the_scene in scenario:
            key += 1
            for _ in range(int(seconds * RATE)):
                t += 1 / RATE
                if fresh:
                    key += 1
                p = machine.tick(t, the_scene, key)
                stream.append((p.feed, machine.state, machine.reason()))
        streams.append(stream)
    assert streams[0] == streams[1]
    assert {state for _, state, _ in streams[0]} == {ex.MOVING, ex.HOLDING, ex.DONE}


def test_a_late_tick_does_not_call_the_feedback_stale():
    # The executor was starved for a second: the feedback that came meanwhile may still be
    # queued behind the tick. Stale only at the next tick on time, if none came.
    machine = started(closed_loop=True, feedback_timeout=0.5)
    machine.feedback(machine.config.base_feed(2.0), 0.0)
    machine.tick(0.05)
    machine.tick(1.05)
    assert not machine.blocked() and machine.state == ex.MOVING
    machine.feedback(machine.config.base_feed(2.1), 1.06)
    machine.tick(1.1)
    assert not machine.blocked()
    machine.tick(2.0)                                          # late again, but not stale
    machine.tick(2.05)                                         # on time: stale
    assert machine.reason().startswith('feedback stale')
