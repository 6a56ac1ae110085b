"""
The moving arm over real DDS: the installed planner and a simulated arm, as processes.

The sim (test/arm_sim.py) plays the streamed setpoints (forward kinematics of Eq. 1) and
publishes obstacles ahead of the played tip at seeded random moments. Every check here is
computed from its log, independently of the node: the played joints from the setpoints, the
exact distances of the played tip and link segments to the published spheres and points
(closed form), the arc lengths along the received paths.

Checked over at least MIN_EVENTS events: no setpoint jump; an obstacle published while it
was still ahead by more than the stopping distance ``feed_speed * (time_budget + margin)``
is never reached (tip outside the clearance, every link outside half the clearance); a new
path equals the old one along the committed prefix; every event ends at the goal or in a
hold or retract whose reason is on /diagnostics. Then an obstacle on the goal (hold), that
leaves again (resume), and closed-loop feedback that lags or stops.
"""

import math

import arm_sim
from mpemda_ros import follow, pipeline
from mpemda_ros import scene as scene_mod
import numpy as np
import pytest
from ros_helpers import NO_EXECUTABLE, planner_executable

N, L = 8, 2.0
START = np.zeros(3)
STRAIGHT = 7.0
CLEARANCE = 0.6
INFLATION = 0.1
FEED_SPEED = 3.0          # m/s: the paper path (P_long 21 m) in about 7 s
TIME_BUDGET = 0.4
MARGIN = 0.3
RATE = 20.0
#: The stopping distance feed_speed * (time_budget + margin) of the contract.
STOP = FEED_SPEED * (TIME_BUDGET + MARGIN)
MIN_EVENTS = 30
#: The trajectory's feed sampling (one point per 0.02 m of feed): a setpoint is a frame of
#: the sampled motion, not the exact pose at its time.
FEED_SAMPLING = 0.02
#: The played joints are on their path (the chord model is exact on a polyline).
ON_PATH = 1e-5
FEEDBACK_TOPIC = 'arm_feedback'
ERROR = 2


def planner_params(**extra):
    """Return the planner's parameters of these runs."""
    params = {'feed_speed': FEED_SPEED, 'time_budget': TIME_BUDGET, 'setpoint_rate': RATE,
              'clearance': CLEARANCE, 'cloud.inflation': INFLATION,
              'execution.margin': MARGIN, 'cloud.timeout': 0.0}
    params.update(extra)
    return params


def sim_args(seed, *extra):
    """Return the sim's command line for one run."""
    return ['--seed', str(seed), '--feed-speed', str(FEED_SPEED), '--stop-distance',
            str(STOP), '--clearance', str(CLEARANCE), '--inflation', str(INFLATION),
            '--num-links', str(N), '--link-length', str(L),
            '--straight-length', str(STRAIGHT)] + [str(a) for a in extra]


def run(params, args, timeout=90.0):
    """Run the planner and the sim; return the log (skip without the executable)."""
    executable = planner_executable()
    if executable is None:
        pytest.skip(NO_EXECUTABLE)
    log, output = arm_sim.run_scenario(executable, params, args, timeout)
    assert 'no_planner' not in log['marks'], 'the sim never heard the planner:\n' + output
    log['output'] = output
    return log


# ---------------------------------------------------------------------------------------
# Independent truths
# ---------------------------------------------------------------------------------------

def eq1_chain(base_x, alpha, theta, link_length=L, start=START):
    """
    Return the joints (N+1, 3) by chaining the homogeneous matrices of Eq. 1 as printed.

    ``^{i-1}_i T = Trans(L, 0, 0) Rot(Z, alpha_i) Rot(Y, theta_i)``: frame i sits L along
    the x axis of frame i-1 and is turned by the yaw and pitch of link i. Frame 0 is the
    platform, a length L behind joint 0 along +X (``^{O_XYZ}_0 T = Trans(dx_0, dy_0,
    dz_0)``), so the origin of frame i is joint i-1 and the tip is L along the x axis of
    frame N.
    """
    def rot_z(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def rot_y(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])

    def trans(x, y=0.0, z=0.0):
        m = np.eye(4)
        m[:3, 3] = (x, y, z)
        return m

    frame = trans(base_x - link_length, start[1], start[2])
    joints = []
    for a, t in zip(alpha, theta):
        frame = frame @ trans(link_length) @ rot_z(a) @ rot_y(t)
        joints.append(frame[:3, 3].copy())
    joints.append((frame @ np.array([link_length, 0, 0, 1.0]))[:3])
    return np.array(joints)


def segment_distances(a, b, points):
    """Return the distance of every segment a[k]-b[k] (S, 3) to every point (P, 3): (S, P)."""
    d = b - a
    dd = np.einsum('ij,ij->i', d, d)
    ap = points[None, :, :] - a[:, None, :]
    safe = np.where(dd > 0, dd, 1.0)   # a point (a == b) is its own foot
    u = np.clip(np.einsum('spj,sj->sp', ap, d) / safe[:, None], 0.0, 1.0)
    foot = a[:, None, :] + u[:, :, None] * d[:, None, :]
    return np.linalg.norm(points[None, :, :] - foot, axis=2)


def obstacle_distance(obstacle, a, b):
    """Return the exact distance of each segment a[k]-b[k] to a published obstacle (S,)."""
    if obstacle['type'] == 'sphere':
        return segment_distances(a, b, obstacle['center'][None])[:, 0] - obstacle['radius']
    return segment_distances(a, b, obstacle['points']).min(axis=1) - obstacle['inflation']


def point_distance(obstacle, points):
    """Return the exact distance of points (P, 3) to a published obstacle (P,)."""
    return obstacle_distance(obstacle, points, points)


def extended(path):
    """Return the path with the rail behind the start point (where the arm starts)."""
    return np.vstack([path[:1] - [N * L, 0.0, 0.0], path])


def path_at(log, t):
    """Return the index of the newest path received at or before ``t``."""
    k = [i for i, p in enumerate(log['paths']) if p['t'] <= t]
    return k[-1] if k else 0


def setpoint_at(log, t):
    """Return the newest setpoint received at or before ``t`` (the first one before any)."""
    sps = [sp for sp in log['setpoints'] if sp['t'] <= t]
    return sps[-1] if sps else log['setpoints'][0]


def ahead_of_tip(log, event):
    """
    Return how far along the path the obstacle of an event was ahead of the played tip.

    The arc length from the tip to the first point of the then-current path within the
    clearance of the obstacle (1 cm samples); -inf when a part of the path behind the tip
    (where the arm lies) is already within it, +inf when no part is.
    """
    path = extended(log['paths'][path_at(log, event['t'])]['points'])
    tip = setpoint_at(log, event['t'])['joints'][-1]
    s_tip, _ = arm_sim.project_to_path(path, tip)
    total = arm_sim.arc_lengths(path)[-1]
    s = np.arange(0.0, total, 0.01)
    samples = np.array([arm_sim.point_at_arc(path, v) for v in s])
    near = point_distance(event['obstacle'], samples) < CLEARANCE
    if not near.any():
        return math.inf
    first = s[np.argmax(near)]
    return -math.inf if first <= s_tip else first - s_tip


# ---------------------------------------------------------------------------------------
# The checks, on one log
# ---------------------------------------------------------------------------------------

def newest_path(log, t):
    """
    Return the index of the newest path a setpoint received at ``t`` may belong to.

    The newest path received, or the next one if it came within 0.5 s (the path and the
    setpoints are two topics: their messages may arrive in either order).
    """
    k = path_at(log, t)
    if k + 1 < len(log['paths']) and log['paths'][k + 1]['t'] <= t + 0.5:
        k += 1
    return k


def on_path(joints, path):
    """Return whether every joint lies on the (extended) path, in path order."""
    arcs, offs = zip(*(arm_sim.project_to_path(path, j) for j in joints))
    return max(offs) <= ON_PATH and bool(np.all(np.diff(arcs) > 0))


def executed_paths(log):
    """
    Return the path each setpoint was played on: the newest one its pose lies on.

    The arm may stay on an older path after a newer one came (a retract along the old
    motion back to the junction of the new one, setpoints of the old plan in flight), but
    it never goes back to a path older than the one it was on: the candidates of a setpoint
    run from the previous setpoint's path to :func:`newest_path`. Asserts that each pose
    lies on one of them (every joint on the path, in path order).
    """
    paths = [extended(p['points']) for p in log['paths']]
    executed = []
    current = 0
    for sp in log['setpoints']:
        on = [k for k in range(current, newest_path(log, sp['t']) + 1)
              if on_path(sp['joints'], paths[k])]
        assert on, 'the played arm at t %.2f s is on none of paths %d-%d' % (
            sp['t'], current, newest_path(log, sp['t']))
        # A path that had not arrived yet when the pose came does not bind the next poses.
        received = [k for k in on if k <= path_at(log, sp['t'])]
        current = received[-1] if received else on[0]
        executed.append((on, current))
    return executed


def check_on_path(log):
    """Check that every played pose lies on a path being executed (:func:`executed_paths`)."""
    executed_paths(log)


def check_no_jump(log):
    """
    Check that successive setpoints are one step of one follow-the-leader motion apart.

    The platform moves at most ``feed_speed`` times the time between the two setpoints
    (plus the motion's feed sampling), and both poses lie on one path (every joint on it,
    in order). Follow-the-leader puts the joints where the path and the feed say, so the
    whole arm then moves continuously; a joint may still move faster than the platform
    where the path turns (up to 3 times on the detours of these runs), so the largest joint
    step is returned, not bounded.
    """
    sps = log['setpoints']
    assert len(sps) > 10, 'no stream'
    executed = executed_paths(log)
    worst = 0.0
    for i in range(1, len(sps)):
        prev, cur = sps[i - 1], sps[i]
        dt = max((cur['stamp'] - prev['stamp']) * 1e-9, 1.0 / RATE)
        feed_step = abs(cur['positions'][0] - prev['positions'][0])
        bound = FEED_SPEED * dt + FEED_SAMPLING + 1e-9
        assert feed_step <= bound, 'the platform jumped %.3f m (bound %.3f m) at t %.2f s' % (
            feed_step, bound, cur['t'])
        assert set(executed[i - 1][0]) & set(executed[i][0]), (
            'successive setpoints at t %.2f and %.2f s lie on no common path' % (
                prev['t'], cur['t']))
        worst = max(worst, float(np.linalg.norm(cur['joints'] - prev['joints'], axis=1).max()))
    return worst


def check_clear(log):
    """Obstacles ahead by more than the stopping distance are never reached; return them."""
    end = log['setpoints'][-1]['t']
    checked = []
    for event in log['events']:
        ahead = ahead_of_tip(log, event)
        event['ahead_checked'] = ahead
        if not ahead > STOP:
            continue
        removed = event['removed'] if event['removed'] is not None else end
        played = [sp for sp in log['setpoints'] if event['t'] <= sp['t'] <= removed]
        for sp in played:
            joints = sp['joints']
            tip = point_distance(event['obstacle'], joints[-1:])[0]
            links = obstacle_distance(event['obstacle'], joints[:-1], joints[1:]).min()
            assert tip >= CLEARANCE - 1e-6, (
                'event %s (%s, ahead %.2f m > stop %.2f m): the tip came within %.3f m at '
                't %.2f s' % (event['id'], event['kind'], ahead, STOP, tip, sp['t']))
            assert links >= CLEARANCE / 2 - 1e-6, (
                'event %s (%s, ahead %.2f m): a link came within %.3f m at t %.2f s' % (
                    event['id'], event['kind'], ahead, links, sp['t']))
        checked.append(event)
    return checked


def check_prefix(log):
    """
    Check that each new path the arm moves onto equals the old one along the prefix kept.

    Where the arm goes over to the new path (:func:`executed_paths`), the old and the new
    path must be the same from the start point to the tip of the pose that goes over (on
    both paths), which is the committed prefix: the tip when the continuation starts ahead
    of it, the junction the arm retracted to otherwise. Returns how many switches were
    compared.
    """
    executed = executed_paths(log)
    compared = 0
    for i in range(1, len(executed)):
        old, new = executed[i - 1][1], executed[i][1]
        if new == old:
            continue
        old_pts = extended(log['paths'][old]['points'])
        new_pts = extended(log['paths'][new]['points'])
        # The first pose on the new path if it is on the old one too (the arm retracted
        # to the junction or is still behind it), else the last pose on the old path.
        pose = i if old in executed[i][0] else i - 1
        s_tip = arm_sim.project_to_path(old_pts, log['setpoints'][pose]['joints'][-1])[0]
        for s in np.append(np.arange(0.0, s_tip, 0.05), s_tip):
            p = arm_sim.point_at_arc(old_pts, s)
            s_new, off = arm_sim.project_to_path(new_pts, p)
            # To the precision of a pose on its path: the pose that goes over may have its
            # tip a hair past the junction.
            assert off <= ON_PATH and abs(s_new - s) <= ON_PATH, (
                'path %d differs from path %d at arc %.2f m of the committed %.2f m '
                '(off by %.3g m)' % (new, old, s, s_tip, off))
        compared += 1
    return compared


def check_outcomes(log):
    """Every event ends at the goal, or in a hold or retract with its reason (ERROR)."""
    outcomes = []
    for event in log['events']:
        kind, blocked = arm_sim.event_outcome(log, event)
        assert kind != 'open', (
            'event %s (t %.2f s) ended neither at the goal nor in a hold or retract; '
            'last status %r' % (event['id'], event['t'], log['diagnostics'][-1:]))
        if blocked is not None:
            # The status of a persisting hold or retract: ERROR, the state, and why.
            assert blocked['level'] == ERROR, blocked
            assert blocked['values'].get('execution') == kind, blocked
            assert len(blocked['message']) > len(kind) + 3, 'no reason: %r' % blocked
        else:
            reached = arm_sim.goal_reached(log, event['t'])
            done = [d for d in log['diagnostics'] if d['t'] >= reached and
                    d['values'].get('execution') == 'done']
            assert done, 'the tip is on the goal but no status says execution done'
        outcomes.append(kind)
    return outcomes


def check_all(log):
    """Run every item-6 check on a log; return the checked events and their outcomes."""
    check_no_jump(log)
    check_on_path(log)
    check_prefix(log)
    return check_clear(log), check_outcomes(log)


# ---------------------------------------------------------------------------------------
# The truths themselves
# ---------------------------------------------------------------------------------------

def test_forward_kinematics_is_eq1():
    rng = np.random.default_rng(5)
    for _ in range(50):
        base = rng.uniform(-16.0, 7.0)
        alpha, theta = rng.uniform(-0.7, 0.7, (2, N))
        start = rng.uniform(-1.0, 1.0, 3)
        ours = eq1_chain(base, alpha, theta, L, start)
        theirs = follow.forward_kinematics([base], alpha[None], theta[None], L, start)[0]
        np.testing.assert_allclose(theirs, ours, atol=1e-12)
        # And the angles read back from the joints (follow.yaw_pitch) are the same angles.
        a, t = follow.yaw_pitch(ours[None])
        np.testing.assert_allclose(a[0], alpha, atol=1e-9)
        np.testing.assert_allclose(t[0], theta, atol=1e-9)


def test_path_geometry_round_trip():
    rng = np.random.default_rng(6)
    path = np.cumsum(rng.normal(size=(12, 3)), axis=0)
    total = arm_sim.arc_lengths(path)[-1]
    for s in rng.uniform(0.0, total, 40):
        p = arm_sim.point_at_arc(path, s)
        back, off = arm_sim.project_to_path(path, p)
        assert off <= 1e-12
        # A self-approaching path may pass the point twice: the arc found is never later.
        assert back <= s + 1e-9
        np.testing.assert_allclose(arm_sim.point_at_arc(path, back), p, atol=1e-9)


def test_distances_are_exact():
    rng = np.random.default_rng(7)
    centre, radius = rng.normal(size=3), 0.7
    sphere = {'type': 'sphere', 'center': centre, 'radius': radius}
    cloud = {'type': 'cloud', 'points': arm_sim.sphere_blob(centre, 0.6, 200),
             'inflation': 0.1}
    a, b = rng.normal(size=(2, 20, 3)) * 3.0
    u = np.linspace(0.0, 1.0, 20001)
    dense = a[:, None, :] + u[None, :, None] * (b - a)[:, None, :]
    primitive = scene_mod.Sphere(radius, scene_mod.Pose.from_xyz_rpy(centre, (0, 0, 0)))
    blob = scene_mod.PointCloud(cloud['points'], inflation=0.1)
    for ob, solid in ((sphere, primitive), (cloud, blob)):
        np.testing.assert_allclose(np.maximum(point_distance(ob, a), 0.0), solid.distance(a),
                                   atol=1e-12)
        exact = obstacle_distance(ob, a, b)
        sampled = np.array([solid.distance(seg).min() for seg in dense])
        # The scene's distance is 0 inside; the sampled minimum is at most 0.2 mm above.
        np.testing.assert_allclose(np.maximum(exact, 0.0), sampled, atol=2e-4)
    np.testing.assert_allclose(arm_sim.sphere_blob(centre, 0.6, 50) - centre,
                               arm_sim.sphere_blob(np.zeros(3), 0.6, 50))
    assert np.allclose(np.linalg.norm(arm_sim.sphere_blob(centre, 0.6, 50) - centre, axis=1),
                       0.6)


# ---------------------------------------------------------------------------------------
# The checks fail on the faults they are for (synthetic logs, no DDS)
# ---------------------------------------------------------------------------------------

def _synthetic_log(path, feeds, t0=0.0):
    """Return a log of the motion of ``path`` played at ``feeds`` (20 Hz from ``t0``)."""
    motion = follow.compute_motion(path, feed_step=0.02)
    log = {'paths': [{'t': t0 - 0.5, 'stamp': 0, 'points': path}], 'setpoints': [],
           'events': [], 'diagnostics': [], 'marks': {'motion': t0}, 'idle': []}
    append_played(log, motion, feeds, t0)
    return log, motion


def append_played(log, motion, feeds, t0):
    """Append setpoints of ``motion`` at ``feeds`` (its frames at or below), 20 Hz from t0."""
    for k, feed in enumerate(feeds):
        i = max(int(np.searchsorted(motion.feeds, feed, side='right')) - 1, 0)
        t = t0 + k / RATE
        log['setpoints'].append({'t': t, 'stamp': int(t * 1e9),
                                 'positions': motion.positions[i],
                                 'joints': motion.joints[i]})


@pytest.fixture(scope='module')
def planned(paper_problem):
    """Return the paper plan's path (the pipeline's) and a detour that leaves it at 12 m."""
    path = pipeline.plan(paper_problem).path
    arcs = arm_sim.arc_lengths(path)
    k = int(np.searchsorted(arcs, 12.0))
    detour = path.copy()
    detour[k + 1:-1] += [0.0, 0.0, 0.3]
    return path, detour, arcs[k]


def test_checks_pass_a_clean_motion(planned):
    path, detour, _ = planned
    log, _ = _synthetic_log(path, np.arange(0.0, 12.0, FEED_SPEED / RATE))
    assert check_no_jump(log) > 0
    assert check_prefix(log) == 0
    # Onto the detour while the tip is still before where it leaves the path.
    log['paths'].append({'t': log['setpoints'][-1]['t'], 'stamp': 0, 'points': detour})
    append_played(log, follow.compute_motion(detour, feed_step=0.02),
                  np.arange(12.0, 14.0, FEED_SPEED / RATE), log['setpoints'][-1]['t'] + 0.05)
    check_no_jump(log)
    assert check_prefix(log) == 1


def test_checks_catch_a_restarted_stream(planned):
    path, _, _ = planned
    feeds = np.arange(0.0, 12.0, FEED_SPEED / RATE)
    log, _ = _synthetic_log(path, np.concatenate([feeds, feeds]))
    with pytest.raises(AssertionError, match='platform jumped'):
        check_no_jump(log)


def test_checks_catch_a_changed_prefix(planned):
    path, detour, leave = planned
    feed = leave + 4.0          # the tip 4 m past where the detour leaves the path
    log, _ = _synthetic_log(path, np.arange(0.0, feed, FEED_SPEED / RATE))
    log['paths'].append({'t': log['setpoints'][-1]['t'], 'stamp': 0, 'points': detour})
    append_played(log, follow.compute_motion(detour, feed_step=0.02),
                  np.arange(feed, feed + 1.0, FEED_SPEED / RATE),
                  log['setpoints'][-1]['t'] + 0.05)
    with pytest.raises(AssertionError, match='no common path'):
        check_no_jump(log)
    with pytest.raises(AssertionError, match='differs'):
        check_prefix(log)


def test_checks_catch_an_obstacle_reached(planned):
    path, _, _ = planned
    log, _ = _synthetic_log(path, np.arange(0.0, 15.0, FEED_SPEED / RATE))
    centre = arm_sim.point_at_arc(path, 14.0)
    obstacle = {'type': 'sphere', 'center': centre, 'radius': 0.2, 'points': None,
                'inflation': 0.0}
    log['events'].append({'id': 0, 'kind': 'marker', 't': 0.0, 'obstacle': obstacle,
                          'removed': None})
    assert ahead_of_tip(log, log['events'][0]) > STOP
    with pytest.raises(AssertionError, match='the tip came within'):
        check_clear(log)
    # Ends neither at the goal nor in a hold.
    with pytest.raises(AssertionError, match='ended neither'):
        check_outcomes(log)
    log['diagnostics'].append({'t': 1.0, 'level': ERROR, 'message': 'holding: blocked',
                               'values': {'execution': 'holding'}})
    assert check_outcomes(log) == ['holding']


# ---------------------------------------------------------------------------------------
# Random events ahead of the tip
# ---------------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def random_runs():
    """Return runs with seeded events (several per run), MIN_EVENTS events at least."""
    logs = []
    events = 0
    seed = 0
    while events < MIN_EVENTS and seed < 14:
        on_blocked = 'retract' if seed % 3 == 2 else 'hold'
        log = run(planner_params(**{'execution.on_blocked': on_blocked}),
                  sim_args(100 + seed, '--events', 5, '--timeout', 60))
        logs.append(log)
        events += len(log['events'])
        seed += 1
    return logs


@pytest.mark.slow
def test_at_least_min_events(random_runs):
    assert sum(len(log['events']) for log in random_runs) >= MIN_EVENTS


@pytest.mark.slow
def test_no_setpoint_jump(random_runs):
    for log in random_runs:
        check_no_jump(log)


@pytest.mark.slow
def test_played_arm_stays_on_its_path(random_runs):
    for log in random_runs:
        check_on_path(log)


@pytest.mark.slow
def test_obstacles_ahead_of_the_stop_distance_are_never_reached(random_runs):
    checked = sum(len(check_clear(log)) for log in random_runs)
    # The sim places most obstacles beyond the stopping distance: the check is not empty.
    assert checked >= MIN_EVENTS // 2


@pytest.mark.slow
def test_new_path_keeps_the_committed_prefix(random_runs):
    assert sum(check_prefix(log) for log in random_runs) > 0


@pytest.mark.slow
def test_every_event_ends_at_goal_hold_or_retract(random_runs):
    for log in random_runs:
        check_outcomes(log)


# ---------------------------------------------------------------------------------------
# An obstacle on the goal; feedback
# ---------------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def goal_run():
    """Return a run with a sphere on the goal mid-motion, held, then taken away."""
    return run(planner_params(), sim_args(7, '--goal-obstacle', '--hold-time', 2.0,
                                          '--timeout', 40))


@pytest.mark.slow
def test_obstacle_on_goal_holds(goal_run):
    log = goal_run
    event = [e for e in log['events'] if e.get('goal')][0]
    blocked = arm_sim.blocked_status(log, event['t'])
    assert blocked is not None and blocked['message'].startswith('holding: '), \
        'no hold for an obstacle on the goal: %r' % log['diagnostics'][-3:]
    assert blocked['level'] == ERROR and blocked['values'].get('execution') == 'holding'
    # Held: the pose stays as it is until the obstacle leaves (after the status and the
    # setpoints in flight).
    held = [sp for sp in log['setpoints'] if blocked['t'] + 0.3 <= sp['t'] <= event['removed']]
    for sp in held:
        np.testing.assert_array_equal(sp['positions'], held[0]['positions'])
    assert check_clear(log), 'the goal obstacle was not ahead by the stopping distance'
    check_no_jump(log)
    check_on_path(log)


@pytest.mark.slow
def test_obstacle_that_leaves_resumes(goal_run):
    log = goal_run
    event = [e for e in log['events'] if e.get('goal')][0]
    assert event['removed'] is not None
    reached = arm_sim.goal_reached(log, event['removed'])
    assert reached is not None, 'the motion did not resume to the goal'
    assert check_outcomes(log) == ['holding']
    moving = [d for d in log['diagnostics'] if event['removed'] <= d['t'] <= reached
              and d['values'].get('execution') == 'moving']
    assert moving, 'no status said moving again after the obstacle left'


@pytest.fixture(scope='module')
def lag_run():
    """Return a closed-loop run whose feedback lags 0.1 s (timeout 0.5 s), with 2 events."""
    return run(planner_params(**{'execution.feedback_topic': FEEDBACK_TOPIC}),
               sim_args(8, '--events', 2, '--feedback-topic', FEEDBACK_TOPIC,
                        '--feedback-lag', 0.1, '--timeout', 50))


@pytest.mark.slow
def test_feedback_that_lags(lag_run):
    log = lag_run
    assert log['feedback'], 'no feedback published'
    check_all(log)
    # The whole run, too, ends at the goal or in a hold or retract.
    assert arm_sim.event_outcome(log, {'t': 0.0})[0] != 'open'


@pytest.mark.slow
def test_feedback_that_lags_is_not_stale(lag_run):
    # The sim publishes at 50 Hz: a lag below execution.feedback_timeout is not stale.
    gaps = np.diff([f['t'] for f in lag_run['feedback']])
    assert gaps.max() < 0.5
    stale = [d for d in lag_run['diagnostics'] if 'feedback stale' in d['message']]
    assert not stale, stale[0]


@pytest.mark.slow
def test_feedback_that_stops_holds_then_resumes():
    log = run(planner_params(**{'execution.feedback_topic': FEEDBACK_TOPIC,
                                'execution.feedback_timeout': 0.5}),
              sim_args(9, '--feedback-topic', FEEDBACK_TOPIC, '--feedback-stop', 1.5,
                       '--feedback-restart', 2.5, '--timeout', 40))
    stop = log['marks']['feedback_stop']
    restart = log['marks']['feedback_restart']
    blocked = arm_sim.blocked_status(log, stop)
    assert blocked is not None and blocked['t'] < restart, 'stale feedback did not hold'
    assert blocked['message'].startswith('holding: ') and 'feedback' in blocked['message']
    held = [sp for sp in log['setpoints'] if blocked['t'] + 0.3 <= sp['t'] <= restart]
    for sp in held:
        np.testing.assert_array_equal(sp['positions'], held[0]['positions'])
    assert arm_sim.goal_reached(log, restart) is not None, 'the motion did not resume'
    check_no_jump(log)
    check_on_path(log)
