"""
In-process tests of the mpemda_planner node over real DDS.

The planner node and a client node share one executor spinning in a background thread;
the client talks to the planner only through topics, services and the parameter services,
exactly as any other node would.
"""

import gc
import math
import threading
import time

from diagnostic_msgs.msg import DiagnosticStatus
from mpemda_ros import conversions as conv
from mpemda_ros import follow, node as node_mod, pipeline, scene as scene_mod, sweep
from mpemda_ros.node import core, worker as worker_mod
from mpemda_ros.problem import PlannerConfig, PlanningProblem, PlanResult, PlanStatus
from nav_msgs.msg import Path
import numpy as np
import pytest
import rclpy
import rclpy.executors
from ros_helpers import (check_plan, NODE, paper_scene, path_of, planner_in_process,
                         point_at_x, sphere_marker, status_values, TIMEOUT, wait_idle,
                         wait_until)
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray


def use_auto(client):
    """Switch the planner to AUTO and wait for the plan that the change triggers."""
    after = client.count('path')
    assert all(r.successful for r in client.set_parameters(variant='AUTO'))
    assert client.wait('path', after, timeout=3 * TIMEOUT) is not None


@pytest.fixture(scope='module')
def ros():
    """
    Yield (planner node, client) spinning in one executor thread of a private context.

    The arm does not move (``execution.auto_start`` false): every plan of these tests
    starts from the initial pose (the moving arm: test_node_motion.py).
    """
    with planner_in_process(parameter_overrides={'execution.auto_start': False}) as pair:
        yield pair


DEFAULTS = {'replan_policy': 'on_invalid', 'n': 1.5, 'variant': 'ES3', 'refine': False}


@pytest.fixture
def fresh(ros):
    """Reset the planner to the paper scene and the default goal before a test."""
    planner, client = ros
    assert wait_idle(planner)
    changed = False
    store = planner.store
    if store.markers:
        client.obstacles_pub.publish(MarkerArray(markers=[Marker(action=Marker.DELETEALL)]))
        deadline = time.monotonic() + TIMEOUT
        while store.markers and time.monotonic() < deadline:
            time.sleep(0.02)
        changed = True
    if store.cloud is not None:
        store.forget_cloud()  # no message clears a cloud (empty clouds are refused)
        changed = True
    reset = {k: v for k, v in DEFAULTS.items() if planner.get_parameter(k).value != v}
    goal, direction = store.goal
    if not np.allclose(goal, [20, 0, 0]) or direction is not None:
        reset['goal'] = [20.0, 0.0, 0.0]
    after = client.count('path')
    if reset:
        assert all(r.successful for r in client.set_parameters(**reset))
    if changed and not reset:
        client.call(client.replan_client, Trigger.Request())
    if changed or reset:
        assert client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], [20, 0, 0]))
        assert wait_idle(planner)
    return planner, client


def test_startup_plan_and_diagnostics(ros):
    _, client = ros
    path = path_of(client.wait('path'))
    check_plan(path, [20, 0, 0], paper_scene())
    status = client.wait_diagnostic(0, 'SUCCEEDED')
    assert status is not None and status.level == DiagnosticStatus.OK
    values = {kv.key: kv.value for kv in status.values}
    for key in ('status', 'reason', 'variant', 'n', 'P_long', 'max_psi_deg', 'min_d_obs',
                'J', 'J100', 'planning_ms'):
        assert key in values
    assert values['status'] == 'SUCCEEDED' and values['variant'] == 'ES3'
    assert float(values['max_psi_deg']) < 42.5 and float(values['min_d_obs']) > 0.6
    assert float(values['J100']) == pytest.approx(100 * float(values['J']), rel=1e-4)


def test_goal_pose_gives_path_to_goal(fresh):
    _, client = fresh
    after = client.count('path')
    goal = [19.0, 0.5, 0.5]
    started = time.monotonic()
    client.publish_goal(goal)
    msg = client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], goal))
    assert msg is not None, 'no path to the new goal'
    latency = time.monotonic() - started
    assert latency < 5.0
    check_plan(path_of(msg), goal, paper_scene())
    assert msg.header.frame_id == 'world'


def test_diagnostics_split_the_time_to_the_path(fresh):
    # The node reports where its time went from accepting an input to publishing the path:
    # the stages add up to it, plan() is within its stage, and it is within the latency
    # the client measures from publishing the goal to receiving the path.
    _, client = fresh
    after, diag = client.count('path'), client.count('diagnostics')
    goal = [19.5, 0.5, 0.5]
    started = time.perf_counter()
    client.publish_goal(goal)
    path = client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], goal))
    assert path is not None
    latency_ms = (time.perf_counter() - started) * 1e3
    # The status of this plan (its input stamp is the path's), not a 1 Hz repeat of the last.
    stamp = str(path.header.stamp.sec * 10 ** 9 + path.header.stamp.nanosec)

    def this_plan(msg):
        return any(s.name.startswith(NODE) and 'SUCCEEDED' in s.message and
                   {kv.key: kv.value for kv in s.values}.get('plan_input_stamp_ns') == stamp
                   for s in msg.status)
    status = client.wait('diagnostics', diag, this_plan)
    assert status is not None
    values = {kv.key: kv.value for kv in status.status[0].values}
    to_path = float(values['input_to_path_ms'])
    stages = {name: float(ms) for name, _, ms in
              (item.rpartition(' ') for item in values['stages_ms'].split(', '))}
    before_path = ['wake', 'prepare', 'plan', 'motion', 'invariants', 'path']
    assert list(stages) == before_path + ['after_path']
    assert sum(stages[k] for k in before_path) == pytest.approx(to_path, abs=0.05)
    assert float(values['planning_ms']) <= stages['plan'] + 0.05
    assert 0.0 < to_path < latency_ms and min(stages.values()) >= 0.0
    # The whole-body clearance, computed after the path went out, is the planner's own
    # guaranteed bound of this path (the same sweep, same scene).
    expected = sweep.sweep_limits(path_of(path), follow.ArmModel(), 7.0,
                                  scene=paper_scene()).min_body_clearance
    assert float(values['min_body_clearance']) == pytest.approx(expected, abs=1e-6)  # 6 digits


def test_trajectory_names_and_timing(fresh):
    _, client = fresh
    traj = client.latest('trajectory')
    names = ['base_feed'] + ['link%d_%s' % (i, a) for i in range(1, 9) for a in ('yaw',
                                                                                 'pitch')]
    assert traj.joint_names == names
    t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec
                  for p in traj.points])
    base = np.array([p.positions[0] for p in traj.points])
    assert len(t) > 10 and np.all(np.diff(t) >= 0) and t[0] == 0.0
    # time = feed / feed_speed (0.5 m/s); the feed is the travel of joint 0.
    assert np.allclose(t * 0.5, base - base[0], atol=1e-6)
    angles = np.array([p.positions[1:] for p in traj.points])
    assert np.all(np.abs(angles) < math.pi)


def test_stream_setpoints_off_and_on_and_a_new_rate(fresh):
    # stream_setpoints: false stops the stream, and its timer while the arm is not in a
    # motion (here it never starts; in a motion the guard keeps it: test_node_motion);
    # true restarts it, also at a rate changed meanwhile.
    planner, client = fresh
    try:
        assert client.set_parameters(stream_setpoints=False)[0].successful
        time.sleep(0.2)
        assert not planner.store.execution.active() and planner._stream_timer.is_canceled()
        before = client.count('setpoints')
        time.sleep(0.4)
        assert client.count('setpoints') == before
        assert client.set_parameters(setpoint_rate=40.0)[0].successful
        time.sleep(0.3)
        assert client.count('setpoints') == before
        assert client.set_parameters(stream_setpoints=True)[0].successful
        # Streaming again, at the new rate: the timer's period (messages per second would
        # be a timing assert).
        assert not planner._stream_timer.is_canceled()
        assert planner._stream_timer.timer_period_ns == 25_000_000  # 40 Hz
        start = client.count('setpoints')
        assert wait_until(lambda: client.count('setpoints') - start >= 10)
    finally:
        reset = client.set_parameters(stream_setpoints=True, setpoint_rate=20.0)
        assert all(r.successful for r in reset)


def test_setpoints_and_cable_commands_stream(fresh):
    _, client = fresh
    after_sp, after_cc = client.count('setpoints'), client.count('cables')
    assert wait_until(lambda: client.count('setpoints') - after_sp >= 5)
    setpoint = client.wait('setpoints', after_sp)
    assert len(setpoint.name) == 17 and len(setpoint.position) == 17
    assert setpoint.name[0] == 'base_feed' and setpoint.name[-1] == 'link8_pitch'
    cables = client.wait('cables', after_cc)
    assert [d.label for d in cables.layout.dim] == ['link', 'cable']
    assert [d.size for d in cables.layout.dim] == [8, 3] and len(cables.data) == 24
    assert all(math.isfinite(v) for v in cables.data)


def test_obstacle_markers_add_modify_delete(fresh):
    _, client = fresh
    scene = paper_scene()
    # A sphere far from the path: on_invalid keeps the plan (no new path).
    after, diag = client.count('path'), client.count('diagnostics')
    client.obstacles_pub.publish(MarkerArray(markers=[sphere_marker(1, (3, 3, 3), 0.5)]))
    assert client.wait_diagnostic(diag, 'still valid') is not None
    assert client.count('path') == after
    # A sphere on the path: replan around it. AUTO (72 candidate paths) finds a way around
    # wherever the sphere sits; a single variant may not (then the old plan stays).
    use_auto(client)
    after = client.count('path')
    mid = point_at_x(path_of(client.latest('path')), 10.0)
    client.obstacles_pub.publish(MarkerArray(markers=[sphere_marker(2, mid, 0.4)]))
    msg = client.wait('path', after)
    assert msg is not None, 'no replan after an obstacle on the path'
    obstacle = scene_mod.Sphere(radius=0.4, pose=scene_mod.Pose.from_xyz_rpy(mid, [0, 0, 0]),
                                name='test')
    check_plan(path_of(msg), [20, 0, 0],
               scene.replace(obstacles=scene.obstacles + (obstacle,)))
    markers = client.wait('markers', 0, lambda m: sum(x.ns == 'obstacles'
                                                      for x in m.markers) == 7)
    assert markers is not None
    # DELETE and DELETEALL: the obstacles go; the plan stays valid, so no replan.
    after, diag = client.count('path'), client.count('diagnostics')
    delete = sphere_marker(2, mid, 0.4)
    delete.action = Marker.DELETE
    client.obstacles_pub.publish(MarkerArray(markers=[delete]))
    assert client.wait_diagnostic(diag, 'still valid') is not None
    diag = client.count('diagnostics')
    client.obstacles_pub.publish(MarkerArray(markers=[Marker(action=Marker.DELETEALL)]))
    assert client.wait_diagnostic(diag, 'still valid') is not None
    assert client.count('path') == after
    # With DELETEALL done, the planner holds only the scene file's obstacles again.
    after = client.count('path')
    client.call(client.replan_client, Trigger.Request())
    markers = client.wait('markers', 0, lambda m: sum(x.ns == 'obstacles'
                                                      for x in m.markers) == 5)
    assert markers is not None


def test_always_policy_replans_on_every_change(fresh):
    _, client = fresh
    assert all(r.successful for r in client.set_parameters(replan_policy='always'))
    time.sleep(0.3)
    after = client.count('path')
    client.obstacles_pub.publish(MarkerArray(markers=[sphere_marker(5, (3, 3, 3), 0.3)]))
    assert client.wait('path', after) is not None


def test_best_effort_cloud_replans_around_points(fresh):
    _, client = fresh
    use_auto(client)
    centre = point_at_x(path_of(client.latest('path')), 16.0)
    rng = np.random.default_rng(3)
    points = centre + rng.normal(scale=0.1, size=(400, 3))
    points[::50] = np.nan  # missing returns are dropped
    after = client.count('path')
    client.cloud_pub.publish(conv.xyz_to_pointcloud2(points, 'world'))
    msg = client.wait('path', after)
    assert msg is not None, 'no replan after a cloud on the path'
    finite = points[np.all(np.isfinite(points), axis=1)]
    cloud = scene_mod.PointCloud(points=finite, inflation=0.1, name='c')
    scene = paper_scene()
    check_plan(path_of(msg), [20, 0, 0], scene.replace(obstacles=scene.obstacles + (cloud,)))


def test_full_garbage_collection_runs_when_idle_after_a_plan(fresh):
    # The worker, not the interpreter, runs the full collections: once it has been idle
    # for IDLE_GC_AFTER after a plan, in its own thread, so that no plan pays for one.
    planner, client = fresh
    worker = planner.worker
    threads = []

    def spy(phase, info):
        if phase == 'stop' and info.get('generation') == 2:
            threads.append(threading.current_thread())
    # Quiescent first: the idle collection of an earlier plan must not be counted here
    # (it may still be running, its callback before the spy, its count after).
    deadline = time.monotonic() + worker_mod.IDLE_GC_AFTER + TIMEOUT
    while worker.gc_due and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(2 * worker_mod.IDLE_GC_AFTER)
    assert not worker.gc_due
    before = worker.full_collections
    gc.callbacks.append(spy)
    try:
        after = client.count('path')
        client.publish_goal([19.5, 0.5, 0.5])
        assert client.wait('path', after) is not None
        deadline = time.monotonic() + worker_mod.IDLE_GC_AFTER + TIMEOUT
        while worker.full_collections == before and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        gc.callbacks.remove(spy)
    assert worker.full_collections == before + 1
    assert not worker.gc_due
    assert worker.thread in threads
    # Idle with nothing new: no further collections.
    time.sleep(3 * worker_mod.IDLE_GC_AFTER)
    assert worker.full_collections == before + 1


def test_cloud_tree_is_built_once_per_message(fresh):
    planner, client = fresh
    # Clear of the path: the validity check builds the cloud and keeps the plan.
    centre = point_at_x(path_of(client.latest('path')), 15.0) + np.array([0.0, 0.0, 2.5])
    points = centre + np.random.default_rng(4).normal(scale=0.1, size=(300, 3))
    client.cloud_pub.publish(conv.xyz_to_pointcloud2(points, 'world'))
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline and (planner.pipeline.cloud_cache is None or
                                           len(planner.pipeline.cloud_cache[2].points) != 300):
        time.sleep(0.02)
    assert wait_idle(planner)
    first = planner.pipeline.cloud_cache[2]
    np.testing.assert_allclose(first.points, points.astype(np.float32), atol=0)
    # A goal-only replan plans with the same cloud object (its KD-tree is not rebuilt).
    after = client.count('path')
    assert client.set_parameters(goal=[20.0, 0.3, 0.0])[0].successful
    assert client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], [20, 0.3, 0]))
    assert wait_idle(planner)
    assert planner.pipeline.cloud_cache[2] is first
    # A new message gives a new cloud.
    client.cloud_pub.publish(conv.xyz_to_pointcloud2(points + 0.01, 'world'))
    deadline = time.monotonic() + TIMEOUT
    while planner.pipeline.cloud_cache[2] is first and time.monotonic() < deadline:
        time.sleep(0.02)
    assert wait_idle(planner)
    assert planner.pipeline.cloud_cache[2] is not first


@pytest.mark.parametrize('values, text', [
    ({'variant': 'XYZ'}, 'unknown variant'),
    ({'n': 0.5}, 'n must be >= 1'),
    ({'psi_max_deg': 43.0}, 'psi_max_deg'),
    ({'link_length': 0.0}, 'link_length'),
    ({'replan_policy': 'sometimes'}, 'replan_policy'),
    ({'aim_distance': 'manhattan'}, 'aim_distance'),
    ({'goal': [1.0, 2.0]}, 'goal'),
    ({'start': [0.0, float('nan'), 0.0]}, 'start'),
    ({'feed_speed': -1.0}, 'feed_speed'),
    ({'cables__radius': 0.0}, 'cables.radius'),
    ({'scene_file': '/nonexistent/scene.yaml'}, 'scene_file'),
])
def test_parameter_refused_leaves_value(ros, values, text):
    _, client = ros
    name = next(iter(values)).replace('__', '.')
    before = client.get_parameter(name)
    results = client.set_parameters(**values)
    assert not results[0].successful
    assert text in results[0].reason or name in results[0].reason
    assert client.get_parameter(name) == before


def test_valid_parameter_change_replans(fresh):
    _, client = fresh
    after, diag = client.count('path'), client.count('diagnostics')
    results = client.set_parameters(n=1.2)
    assert results[0].successful
    assert client.get_parameter('n') == 1.2
    msg = client.wait('path', after)
    assert msg is not None
    # The 1 Hz repeat of the previous status may come first: wait for the new plan's.
    status = client.wait('diagnostics', diag, lambda m: any(
        s.name.startswith(NODE) and 'SUCCEEDED' in s.message and
        {kv.key: kv.value for kv in s.values}.get('n') == '1.2' for s in m.status))
    assert status is not None


def test_refine_parameter_reports_J_before_and_after(fresh):
    """refine: true refines the plan and diagnostics report J x 100 before and after."""
    _, client = fresh
    after, diag = client.count('path'), client.count('diagnostics')
    assert all(r.successful for r in client.set_parameters(refine=True))
    msg = client.wait('path', after, timeout=3 * TIMEOUT)
    assert msg is not None
    status = client.wait('diagnostics', diag, lambda m: any(
        s.name.startswith(NODE) and 'J100_after_refine' in {kv.key for kv in s.values}
        for s in m.status), timeout=3 * TIMEOUT)
    assert status is not None
    values = {kv.key: kv.value for kv in status.status[0].values}
    before, after_J = float(values['J100_before_refine']), float(values['J100_after_refine'])
    assert after_J >= before > 0.0
    assert float(values['J100']) == pytest.approx(after_J, rel=1e-4)
    check_plan(path_of(msg), [20, 0, 0], paper_scene())


class _BlockingPlanner:
    """A planner stand-in: the first call waits for its cancel callback (up to a bound)."""

    def __init__(self, real, block_s=3.0):
        self.real, self.block_s = real, block_s
        self.calls = []               # (kinds of the call, cancelled, seconds waited)
        self.started = threading.Event()

    def __call__(self, problem, cancel=None):
        if self.calls:
            self.calls.append(('real', None, 0.0))
            return self.real(problem, cancel)
        self.started.set()
        t0 = time.monotonic()
        while time.monotonic() - t0 < self.block_s:
            if cancel is not None and cancel():
                self.calls.append(('first', True, time.monotonic() - t0))
                return PlanResult(status=PlanStatus.CANCELLED, reason='cancelled')
            time.sleep(0.005)
        self.calls.append(('first', False, time.monotonic() - t0))
        return self.real(problem, cancel)


def test_obstacles_preempt_a_goal_plan_once(fresh, monkeypatch):
    """A new obstacle set preempts a running plan that did not react to obstacles yet."""
    planner, client = fresh
    fake = _BlockingPlanner(core.plan)
    monkeypatch.setattr(core, 'plan', fake)
    after = client.count('path')
    client.publish_goal([19.0, 0.0, 0.0])
    assert fake.started.wait(TIMEOUT)
    client.obstacles_pub.publish(MarkerArray(markers=[sphere_marker(7, (3, 3, 3), 0.3)]))
    msg = client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], [19, 0, 0]))
    assert msg is not None
    assert fake.calls[0][:2] == ('first', True) and fake.calls[0][2] < 1.0
    monkeypatch.undo()
    client.obstacles_pub.publish(MarkerArray(markers=[Marker(action=Marker.DELETEALL)]))


def test_obstacles_do_not_preempt_a_plan_for_obstacles(fresh, monkeypatch):
    """A plan already started for an obstacle change runs on (no starvation at 50 Hz)."""
    planner, client = fresh
    assert all(r.successful for r in client.set_parameters(replan_policy='always'))
    assert wait_idle(planner)
    fake = _BlockingPlanner(core.plan, block_s=0.6)
    monkeypatch.setattr(core, 'plan', fake)
    client.obstacles_pub.publish(MarkerArray(markers=[sphere_marker(8, (3, 3, 3), 0.3)]))
    assert fake.started.wait(TIMEOUT)
    for k in range(10):
        client.obstacles_pub.publish(MarkerArray(markers=[
            sphere_marker(8, (3, 3, 3 + 0.01 * k), 0.3)]))
        time.sleep(0.02)
    assert wait_idle(planner)
    assert fake.calls[0][:2] == ('first', False)
    monkeypatch.undo()
    client.obstacles_pub.publish(MarkerArray(markers=[Marker(action=Marker.DELETEALL)]))


def test_replan_and_cancel_services(fresh):
    _, client = fresh
    after = client.count('path')
    response = client.call(client.replan_client, Trigger.Request())
    assert response.success
    assert client.wait('path', after) is not None
    response = client.call(client.cancel_client, Trigger.Request())
    assert response.message in ('no plan running', 'cancelling the running plan')


def test_cancel_stops_a_running_plan(fresh):
    _, client = fresh
    # AUTO sweeps 21 values of n: long enough to be cancelled while it runs.
    diag = client.count('diagnostics')
    assert client.set_parameters(variant='AUTO')[0].successful
    deadline = time.monotonic() + 5.0
    cancelled = False
    while time.monotonic() < deadline and not cancelled:
        cancelled = client.call(client.cancel_client, Trigger.Request()).success
    if cancelled:
        assert client.wait_diagnostic(diag, 'CANCELLED') is not None


def test_late_joiner_gets_last_plan(ros):
    planner, client = ros
    latest = client.latest('path')
    context = planner.context
    late = rclpy.create_node('late_joiner', context=context)
    got = {}
    events = {k: threading.Event() for k in ('path', 'trajectory', 'markers')}

    def keep(key):
        def callback(msg):
            got[key] = msg
            events[key].set()
        return callback
    late.create_subscription(Path, 'planned_path', keep('path'), node_mod.LATCHED_QOS)
    late.create_subscription(JointTrajectory, 'joint_trajectory', keep('trajectory'),
                             node_mod.LATCHED_QOS)
    late.create_subscription(MarkerArray, 'planner_markers', keep('markers'),
                             node_mod.LATCHED_QOS)
    # The late joiner spins in an executor of its own: removing a node from the planner's
    # executor while its spin thread waits raced with that wait on a loaded machine and
    # left the planner deaf to later requests.
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(late)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        for key, event in events.items():
            assert event.wait(TIMEOUT), 'late joiner got no %s' % key
        assert np.allclose(path_of(got['path']), path_of(latest))
    finally:
        executor.shutdown(timeout_sec=TIMEOUT)
        spinner.join(TIMEOUT)
        late.destroy_node()


def test_preemption_answers_newest_goal(fresh):
    _, client = fresh
    after = client.count('path')
    goals = [[19.0, 0.0, 0.0], [19.5, 0.5, 0.0], [19.0, 0.5, 0.5]]
    for goal in goals:
        client.publish_goal(goal)
    msg = client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], goals[-1]))
    assert msg is not None
    time.sleep(0.5)
    assert np.allclose(path_of(client.latest('path'))[-1], goals[-1])


@pytest.mark.parametrize('action, text', [
    (lambda c: c.publish_goal([19, 0, 0], frame='map'), "'map'"),
    (lambda c: c.publish_goal([float('nan'), 0, 0]), 'non-finite'),
    (lambda c: c.publish_goal([10.0, -2.0, -1.0]), 'inside an obstacle'),
    (lambda c: c.publish_goal([20.0, 9.0, 0.0]), 'outside the walls'),
    (lambda c: c.obstacles_pub.publish(MarkerArray(markers=[
        sphere_marker(9, (3, 3, 3), 0.5, kind=Marker.ARROW)])), 'ARROW'),
    (lambda c: c.obstacles_pub.publish(MarkerArray(markers=[
        sphere_marker(9, (3, 3, 3), 0.5, frame='odom')])), "'odom'"),
    (lambda c: c.cloud_pub.publish(conv.xyz_to_pointcloud2(np.zeros((0, 3)), 'world')),
     'empty cloud'),
    (lambda c: c.cloud_pub.publish(conv.xyz_to_pointcloud2(
        np.full((5, 3), np.nan), 'world')), 'empty cloud'),
    (lambda c: c.cloud_pub.publish(PointCloud2(header=Header(frame_id='world'), width=3,
                                               height=1, point_step=12, row_step=36)),
     'lacks field'),
])
def test_bad_input_warns_and_keeps_plan(fresh, action, text):
    _, client = fresh
    path_before = path_of(client.latest('path'))
    after, diag = client.count('path'), client.count('diagnostics')
    action(client)
    status = client.wait_diagnostic(diag, text)
    assert status is not None, 'no diagnostics naming %r' % text
    assert status.level in (DiagnosticStatus.WARN, DiagnosticStatus.ERROR)
    time.sleep(0.2)
    assert client.count('path') == after
    assert np.allclose(path_of(client.latest('path')), path_before)


def test_infeasible_goal_keeps_plan(fresh):
    _, client = fresh
    after, diag = client.count('path'), client.count('diagnostics')
    # Beside and behind the end of the straight feed: no path bends that sharply.
    client.publish_goal([3.0, 3.0, 0.0])
    status = client.wait('diagnostics', diag, lambda m: m.status[0].level ==
                         DiagnosticStatus.ERROR)
    assert status is not None
    assert client.count('path') == after


def _blob_on_the_path(client, x, seed):
    """Publish a 400-point cloud blob on the current path at ``x``; return its points."""
    centre = point_at_x(path_of(client.latest('path')), x)
    points = centre + np.random.default_rng(seed).normal(scale=0.3, size=(400, 3))
    client.cloud_pub.publish(conv.xyz_to_pointcloud2(points, 'world'))
    return points


def test_fallback_finds_the_detour_that_the_configured_variant_misses(fresh):
    """
    ES3 n = 1.2 alone violates a limit around a blob; its fallback publishes a detour.

    Independent truth: the same problem planned in process without the fallback is not
    feasible, and the published path keeps the clearance of the blob (check_plan).
    """
    planner, client = fresh
    after = client.count('path')
    assert all(r.successful for r in client.set_parameters(n=1.2))
    assert client.wait('path', after) is not None and wait_idle(planner)
    after, diag = client.count('path'), client.count('diagnostics')
    points = _blob_on_the_path(client, 13.0, seed=0)
    msg = client.wait('path', after, timeout=3 * TIMEOUT)
    assert msg is not None, 'no detour published'
    cloud = scene_mod.PointCloud(points=points, inflation=0.1, name='blob')
    scene = paper_scene()
    blobbed = scene.replace(obstacles=scene.obstacles + (cloud,))
    check_plan(path_of(msg), [20, 0, 0], blobbed)
    status = client.wait('diagnostics', diag, lambda m: m.status and status_values(
        m.status[0]).get('fallback') == 'True')
    assert status is not None, 'the diagnostics do not say the path came from the fallback'
    values = status_values(status.status[0])
    assert values['requested_variant'] == 'ES3' and values['status'] == 'SUCCEEDED'
    assert values['variant'] != '' and values['stage'] in ('mpemda', 'complete', 'refine')
    alone = pipeline.plan(PlanningProblem.from_scene(blobbed, PlannerConfig.from_flat(
        variant='ES3', n=1.2, body_clearance=False, fallback=False)))
    assert not alone.succeeded


def test_without_fallback_the_variant_keeps_the_last_plan(fresh):
    """fallback: false reports the configured variant's failure and publishes nothing new."""
    planner, client = fresh
    after = client.count('path')
    assert all(r.successful for r in client.set_parameters(n=1.2, fallback=False))
    assert client.wait('path', after) is not None and wait_idle(planner)
    after, diag = client.count('path'), client.count('diagnostics')
    _blob_on_the_path(client, 13.0, seed=0)
    status = client.wait('diagnostics', diag, lambda m: m.status and status_values(
        m.status[0]).get('status') in ('LIMIT_VIOLATED', 'COLLISION', 'ORBITING'))
    assert status is not None
    assert wait_idle(planner) and client.count('path') == after
