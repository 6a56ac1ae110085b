"""
The moving arm in the node: replans continue the motion, the guard holds a blocked arm.

First the node's pipeline without DDS, on a virtual clock (the stream ticks driven by the
test), then the node over real DDS, whose setpoints a client records. Truths: the
follow-the-leader chain of the published paths (follow.joint_positions), the arm's pose
from the streamed yaw and pitch (follow.forward_kinematics, Eq. 1) and brute-force
distances of the links to the obstacles.
"""

import itertools
import math
import time

from diagnostic_msgs.msg import DiagnosticStatus
from mpemda_ros import follow, resources
from mpemda_ros import scene as scene_mod
from mpemda_ros.node import execution as ex, parameters, planning
from mpemda_ros.node.inputs import IDLE, InputStore
import node_output
import numpy as np
import pytest
from ros_helpers import (path_of, planner_in_process, sphere_marker, status_values, TIMEOUT,
                         wait_status, wait_until)
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

ARM = follow.ArmModel(num_links=8, link_length=2.0)
RATE = 20.0


class Recorder(node_output.Recorder):
    """The recorder whose ('plan', Plan, trajectory) calls carry the stream's trajectory."""

    def publish_plan(self, plan, frame_id):
        self.calls.append(('plan', plan, self.store.execution.trajectory()))


class Node:
    """The node's pipeline, its store and the stream, on a virtual clock."""

    def __init__(self, **settings):
        self.settings = dict(parameters.DEFAULTS, **settings)
        clock = itertools.count(1_000_000_000, 1_000)
        self.store = InputStore(self.settings, scene_mod.load_scene(
            resources.default_scene_path()), lambda: next(clock))
        self.output = Recorder(self.store)
        self.pipeline = planning.Pipeline(self.store, self.output)
        self.t = time.monotonic()
        self.pipeline.clock = lambda: self.t
        self.stream = []
        self.handle('startup')

    @property
    def arm(self):
        return self.store.execution

    def handle(self, kind=None):
        """Run the worker's pending request (after ``kind``, when given)."""
        if kind:
            self.store.request(kind)
        work = self.store.next_request(0.0)
        assert work is not IDLE and work is not None
        self.pipeline.handle(*work)
        self.store.finish()

    def tick(self, seconds):
        """Stream for ``seconds`` as the shell's timer does (the guard on the latest scene)."""
        for _ in range(int(round(seconds * RATE))):
            self.t += 1.0 / RATE
            scene, serial = self.pipeline.latest_scene()
            self.stream.append(self.arm.tick(self.t, scene, serial))
            if self.arm.changed and self.arm.guard_blocked():
                self.store.request('blocked')

    def until(self, predicate, seconds=120.0):
        for _ in range(int(seconds * RATE)):
            if predicate():
                return True
            self.tick(1.0 / RATE)
        return predicate()


def paper_scene():
    return scene_mod.load_scene(resources.default_scene_path())


def sphere(xyz, radius, name='blob'):
    return scene_mod.Sphere(radius=radius, pose=scene_mod.Pose.from_xyz_rpy(xyz, [0, 0, 0]),
                            name=name)


def body_distance(scene, joints, samples=101):
    """Return the least distance of the links of one pose (N+1, 3) to the scene (sampled)."""
    joints = np.asarray(joints, float)
    t = np.linspace(0, 1, samples)[:, None, None]
    points = (joints[:-1][None] * (1 - t) + joints[1:][None] * t).reshape(-1, 3)
    return float(np.min(scene.distance(points)))


def pose(setpoint):
    return np.asarray(setpoint.motion.joints[setpoint.index])


def chain_bound(paths, step, gap, resolution=0.005):
    """Return the most any joint of the chains of ``paths`` moves over a feed of step + 2 gap."""
    width = int(math.ceil((step + 2 * gap) / resolution))
    bound = 0.0
    for path in paths:
        motion = follow.compute_motion(path, ARM, 7.0, feed_step=planning.FEED_STEP)
        chain = follow.joint_positions(path, np.arange(0.0, motion.feed_end, resolution), ARM)
        bound = max([bound] + [np.max(np.linalg.norm(chain[k:] - chain[:-k], axis=2))
                               for k in range(1, width + 1)])
    return bound


def common_rows(a, b):
    """Return how many leading rows two paths share."""
    k = 0
    while k < min(len(a), len(b)) and np.allclose(a[k], b[k], atol=1e-9):
        k += 1
    return k


# ---------------------------------------------------------------------- the pipeline
def test_a_goal_during_the_motion_keeps_the_path_behind_the_tip():
    node = Node()
    old = node.store.plan
    node.tick(20.0)                                        # feed 10: the tip at arc 10.1
    feed = node.arm.feed
    tip = ex.tip_arc(old.motion, feed)
    assert tip > 7.0 and node.arm.state == ex.MOVING
    node.store.set_goal(np.array([19.0, 1.0, 0.5]), None, 0)
    node.handle()
    new = node.store.plan
    assert new is not old and np.allclose(new.result.path[-1], [19.0, 1.0, 0.5])
    assert node.arm.motion is new.motion and node.arm.feed == feed
    kept = new.result.info['kept_arc']
    assert kept >= ex.tip_arc(old.motion, feed + 0.75) - 1e-6    # the stopping distance
    # The new path is the old one up to the kept arc: every old vertex before it.
    arcs = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(old.result.path, axis=0),
                                                         axis=1))])
    assert common_rows(old.result.path, new.result.path) >= np.searchsorted(arcs, kept)
    # The pose streamed now is a pose of the new chain (the body is on the kept prefix).
    now = node.arm.tick(node.t, *node.pipeline.latest_scene())
    assert np.allclose(pose(now), follow.joint_positions(
        new.result.path, [now.motion.feeds[now.index]], ARM)[0], atol=1e-9)
    # joint_trajectory starts at the current state.
    positions, times = [c for c in node.output.calls if c[0] == 'plan'][-1][2]
    assert times[0] == 0.0 and positions[0, 0] == pytest.approx(
        node.arm.config.base_feed(feed), abs=planning.FEED_STEP)
    node.until(lambda: node.arm.state == ex.DONE)
    feeds = np.array([p.feed for p in node.stream])
    assert np.all(np.abs(np.diff(feeds)) <= 0.5 / RATE + 1e-12)
    gap = max(np.max(np.diff(old.motion.feeds)), np.max(np.diff(new.motion.feeds)))
    moves = [np.max(np.linalg.norm(pose(b) - pose(a), axis=1))
             for a, b in zip(node.stream[:-1], node.stream[1:])]
    assert max(moves) <= chain_bound([new.result.path], 0.5 / RATE, gap) + 1e-9
    assert np.linalg.norm(pose(node.stream[-1])[-1] - [19.0, 1.0, 0.5]) < 1e-6


def test_a_goal_after_the_motion_starts_from_where_the_arm_is():
    node = Node()
    old = node.store.plan
    assert node.until(lambda: node.arm.state == ex.DONE)
    end = node.arm.feed
    node.store.set_goal(np.array([21.0, 0.5, 0.0]), None, 0)
    node.handle()
    new = node.store.plan
    assert new is not old
    # The whole old path is kept: the arm lies on it with the tip on the old goal.
    assert common_rows(old.result.path, new.result.path) == len(old.result.path)
    assert node.arm.state == ex.MOVING and node.arm.feed == end
    node.until(lambda: node.arm.state == ex.DONE)
    assert np.linalg.norm(pose(node.stream[-1])[-1] - [21.0, 0.5, 0.0]) < 1e-6


def test_a_continuation_behind_the_tip_retracts_first_when_allowed():
    for on_blocked in ex.ON_BLOCKED:
        node = Node(**{'execution.on_blocked': on_blocked})
        old = node.store.plan
        node.until(lambda: node.arm.state == ex.DONE)
        end = node.arm.feed
        node.store.set_goal(np.array([22.0, -1.0, 0.0]), None, 0)
        node.handle()
        if on_blocked == 'hold':
            # No continuation from the tip: the plan from further back is not taken.
            assert node.store.plan is old and node.arm.state == ex.DONE
            level, message, values = node.output.statuses()[-1]
            assert level == 'ERROR' and message.startswith('NOT_TAKEN: the new plan')
            assert values['execution'] == 'done'
            continue
        new = node.store.plan
        assert new is not old and node.arm.state == ex.RETRACTING
        start = len(node.stream)
        assert node.until(lambda: node.arm.state == ex.DONE)
        feeds = np.array([p.feed for p in node.stream[start:]])
        turn = int(np.argmin(feeds))
        assert np.all(np.diff(feeds[:turn + 1]) <= 1e-12)     # back along the old motion
        assert np.all(np.diff(feeds[turn:]) >= -1e-12)        # then on along the new one
        assert feeds[turn] < end and np.all(np.abs(np.diff(feeds)) <= 0.5 / RATE + 1e-12)
        kept = new.result.info['kept_arc']
        assert ex.tip_arc(old.motion, feeds[turn]) == pytest.approx(kept, abs=1e-6)
        assert np.linalg.norm(pose(node.stream[-1])[-1] - [22.0, -1.0, 0.0]) < 1e-6


def test_new_obstacles_on_the_way_give_a_continuation_the_arm_takes_without_a_jump():
    node = Node()
    old = node.store.plan
    node.tick(18.0)                                        # feed 9
    blob = sphere([14.5, 0.5, -1.2], 0.5)
    node.store.set_markers({('t', 1): blob}, 0)
    node.handle()
    new = node.store.plan
    assert new is not old and node.arm.motion is new.motion
    assert evaluation_clearance(new.result.path, blob) >= 0.6
    start = len(node.stream)
    node.until(lambda: node.arm.state == ex.DONE)
    limit = node.arm.limit
    scene = paper_scene().replace(obstacles=paper_scene().obstacles + (blob,))
    assert min(body_distance(scene, pose(p)) for p in node.stream[start:]) >= limit
    feeds = np.array([p.feed for p in node.stream])
    assert np.all(np.abs(np.diff(feeds)) <= 0.5 / RATE + 1e-12)


def evaluation_clearance(path, obstacle, spacing=0.01):
    """Return the least distance of a polyline to one obstacle (sampled every 1 cm)."""
    points = []
    for a, b in zip(path[:-1], path[1:]):
        count = int(math.ceil(np.linalg.norm(b - a) / spacing)) + 1
        points.append(a + np.linspace(0, 1, count)[:, None] * (b - a))
    return float(np.min(obstacle.distance(np.vstack(points))))


def test_without_a_continuation_the_arm_holds_clear_of_the_obstacle_until_it_leaves():
    node = Node()
    old = node.store.plan
    node.tick(18.0)
    blob = sphere([14.5, 0.5, -1.2], 3.0)
    node.store.set_markers({('t', 1): blob}, 0)
    node.handle()                                          # no continuation the arm can take
    assert node.store.plan is old
    start = len(node.stream)
    node.tick(10.0)
    assert node.arm.state == ex.HOLDING and node.arm.guard_blocked()
    node.handle()                                          # the guard's request
    level, message, values = node.output.statuses()[-1]
    assert level == 'ERROR' and message.startswith('holding: the motion ahead brings link')
    assert 'blob' in message and values['execution'] == 'holding'
    assert float(values['feed']) == pytest.approx(node.arm.config.base_feed(node.arm.feed))
    scene = paper_scene().replace(obstacles=paper_scene().obstacles + (blob,))
    assert min(body_distance(scene, pose(p)) for p in node.stream[start:]) >= 0.6 - 1e-6
    held = node.arm.feed
    node.tick(3.0)
    assert node.arm.feed == held
    node.store.set_markers({}, 0)                          # the obstacle leaves
    node.handle()
    node.until(lambda: node.arm.state == ex.DONE)
    assert node.arm.state == ex.DONE
    assert node.output.statuses()[-1][0] == 'OK'


# ---------------------------------------------------------------------- over DDS
SPEED = 2.0


@pytest.fixture
def moving():
    """
    Yield (planner, client, hold, resume) of a planner whose arm moves at 2 m/s.

    A margin of 1 s: a plan that takes longer than its budget on a loaded machine still
    finds the arm on the prefix it keeps.
    """
    overrides = {'feed_speed': SPEED, 'execution.margin': 1.0}
    with planner_in_process(parameter_overrides=overrides) as (planner, client):
        hold = client.node.create_client(Trigger, '%s/hold' % client.planner)
        resume = client.node.create_client(Trigger, '%s/resume' % client.planner)
        yield planner, client, hold, resume


def setpoints(client, after=0):
    with client._cond:
        return [msg for _, msg in client.received['setpoints'][after:]]


def arm_pose(msg):
    """Return the joints (N+1, 3) of a joint_setpoints message (Eq. 1 from yaw and pitch)."""
    q = np.asarray(msg.position)
    return follow.forward_kinematics([q[0]], [q[1::2]], [q[2::2]], ARM.link_length)[0]


def test_over_dds_a_new_goal_mid_motion_continues_the_stream(moving):
    planner, client, _, _ = moving
    first = path_of(client.wait('path'))
    after = client.count('path')
    # Until the tip has left the straight feed (feed 9 m, base_feed -7 m).
    assert client.wait('setpoints', 0, lambda m: m.position[0] > -7.0, timeout=3 * TIMEOUT)
    goal = [19.0, 1.0, 0.5]
    client.publish_goal(goal)
    new = client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], goal))
    assert new is not None
    new = path_of(new)
    assert common_rows(first, new) >= 3                    # start, knee, a vertex behind
    trajectory = client.wait('trajectory', 1)
    assert trajectory.points[0].time_from_start.sec == 0
    assert trajectory.points[0].time_from_start.nanosec == 0
    assert trajectory.points[0].positions[0] > -7.0        # from the current state
    assert wait_until(lambda: planner.store.execution.state == ex.DONE, 3 * TIMEOUT)
    time.sleep(0.2)
    stream = setpoints(client)
    base = np.array([m.position[0] for m in stream])
    step = SPEED / RATE
    # The frame streamed at a feed is the motion's last sample before it (0.02 m apart).
    assert np.all(np.abs(np.diff(base)) <= step + planning.FEED_STEP + 1e-9)
    assert np.all(np.diff(base) >= -1e-9)                  # never back toward the start
    poses = [arm_pose(m) for m in stream]
    moves = [np.max(np.linalg.norm(b - a, axis=1)) for a, b in zip(poses[:-1], poses[1:])]
    assert max(moves) <= chain_bound([first, new], step, planning.FEED_STEP * 2) + 1e-6
    assert np.linalg.norm(poses[-1][-1] - goal) < 1e-6
    status = wait_status(client, 0, lambda s: status_values(s).get('execution') == 'done')
    assert status is not None
    assert float(status_values(status)['feed']) == pytest.approx(base[-1], abs=1e-4)


def test_over_dds_hold_and_resume(moving):
    planner, client, hold, resume = moving
    assert client.wait('setpoints', 0, lambda m: m.position[0] > -14.0)
    response = client.call(hold, Trigger.Request())
    assert response.success
    diag = client.count('diagnostics')
    status = wait_status(client, diag, lambda s: status_values(s).get('execution') ==
                         'holding')
    assert status is not None
    after = client.count('setpoints')
    assert wait_until(lambda: client.count('setpoints') - after >= 10)
    held = {m.position[0] for m in setpoints(client, after)}
    assert len(held) == 1
    assert client.call(resume, Trigger.Request()).success
    value = held.pop()
    assert client.wait('setpoints', after, lambda m: m.position[0] > value + 0.5)


def test_over_dds_an_obstacle_ahead_holds_the_arm_clear_of_it_until_it_leaves(moving):
    planner, client, _, _ = moving
    assert client.wait('setpoints', 0, lambda m: m.position[0] > -7.0, timeout=3 * TIMEOUT)
    diag, after = client.count('diagnostics'), client.count('setpoints')
    client.obstacles_pub.publish(MarkerArray(markers=[sphere_marker(1, (14.5, 0.5, -1.2),
                                                                    3.0)]))
    status = wait_status(client, diag, lambda s: s.message.startswith('holding: '))
    assert status is not None and status.level == DiagnosticStatus.ERROR
    assert status_values(status)['execution'] == 'holding'
    time.sleep(0.5)
    blob = sphere([14.5, 0.5, -1.2], 3.0)
    stream = setpoints(client, after)
    assert min(body_distance(scene_mod.Scene(obstacles=(blob,), walls=(), start=np.zeros(3),
                                             straight_length=7.0, goal=np.zeros(3)),
                             arm_pose(m)) for m in stream) >= 0.6 - 1e-6
    held = stream[-1].position[0]
    # joint_trajectory holds too: the current frame alone, for a controller that runs it.
    hold_trajectory = client.wait('trajectory', 0, lambda m: len(m.points) == 1)
    assert hold_trajectory is not None
    assert hold_trajectory.points[0].positions[0] == pytest.approx(held, abs=1e-9)
    trajectories = client.count('trajectory')
    client.obstacles_pub.publish(MarkerArray(markers=[Marker(action=Marker.DELETEALL)]))
    # Resumed: the motion from the current state to its end again.
    assert client.wait('trajectory', trajectories, lambda m: len(m.points) > 1,
                       timeout=2 * TIMEOUT) is not None
    assert client.wait('setpoints', len(stream) + after,
                       lambda m: m.position[0] > held + 0.5, timeout=2 * TIMEOUT)
    assert wait_until(lambda: planner.store.execution.state == ex.DONE, 3 * TIMEOUT)


def test_over_dds_closed_loop_follows_the_feedback_and_holds_when_it_stops():
    overrides = {'feed_speed': SPEED, 'execution.feedback_topic': 'arm_feedback',
                 'execution.feedback_timeout': 0.5}
    with planner_in_process(parameter_overrides=overrides) as (planner, client):
        status = wait_status(client, 0, lambda s: 'no feedback yet' in s.message)
        assert status is not None and status.level == DiagnosticStatus.ERROR
        assert status.message.startswith('holding: ')
        publisher = client.node.create_publisher(JointState, 'arm_feedback', 10)
        assert wait_until(lambda: publisher.get_subscription_count() > 0)
        # Feedback without base_feed is rejected, and the arm does not move.
        diag = client.count('diagnostics')
        publisher.publish(JointState(name=['link1_yaw'], position=[0.0]))
        status = wait_status(client, diag, lambda s: 'feedback_topic rejected' in s.message)
        assert status is not None and "no joint 'base_feed'" in status.message
        assert client.count('setpoints') == 0
        # An arm that is at base_feed -12 m and follows every setpoint.
        position = [-12.0]
        after = client.count('setpoints')

        def follow_setpoints():
            latest = client.latest('setpoints')
            if latest is not None and client.count('setpoints') > after:
                position[0] = latest.position[0]
            publisher.publish(JointState(name=['base_feed'], position=[position[0]]))
            return position[0] > -9.0

        assert wait_until(follow_setpoints, 2 * TIMEOUT, period=0.05)
        first = setpoints(client, after)
        moving = [m.position[0] for m in first if m.position[0] > -12.5]
        assert moving and moving[0] < -11.5                # from where the arm is
        status = wait_status(client, 0, lambda s: status_values(s).get('execution') ==
                             'moving')
        assert status is not None
        # The feedback stops: the stream holds and says why.
        diag = client.count('diagnostics')
        status = wait_status(client, diag, lambda s: s.message.startswith(
            'holding: feedback stale'))
        assert status is not None and status.level == DiagnosticStatus.ERROR
        held = client.count('setpoints')
        assert wait_until(lambda: client.count('setpoints') - held >= 5)
        assert len({m.position[0] for m in setpoints(client, held)}) == 1


def trajectory_pose(point):
    """Return the joints (N+1, 3) of a joint_trajectory point (the setpoints' layout)."""
    return arm_pose(JointState(position=list(point.positions)))


def test_over_dds_without_setpoints_the_guard_holds_joint_trajectory():
    # stream_setpoints: false, no feedback: a controller executes joint_trajectory. The
    # guard still runs while the arm is in its motion, and an obstacle on the way makes the
    # trajectory the current frame alone; the stream timer stops once the motion is done.
    overrides = {'feed_speed': SPEED, 'execution.margin': 1.0, 'stream_setpoints': False}
    with planner_in_process(parameter_overrides=overrides) as (planner, client):
        arm = planner.store.execution
        assert client.wait('path') is not None
        # Until the tip has left the straight feed (base_feed -7 m), as the arm runs it.
        assert wait_until(lambda: arm.config.base_feed(arm.current_feed()) > -7.0,
                          3 * TIMEOUT)
        assert not planner._stream_timer.is_canceled() and arm.state == ex.MOVING
        trajectories = client.count('trajectory')
        client.obstacles_pub.publish(MarkerArray(markers=[sphere_marker(1, (14.5, 0.5, -1.2),
                                                                        3.0)]))
        held = client.wait('trajectory', trajectories, lambda m: len(m.points) == 1,
                           timeout=2 * TIMEOUT)
        assert held is not None and arm.state == ex.HOLDING
        blob = scene_mod.Scene(obstacles=(sphere([14.5, 0.5, -1.2], 3.0),), walls=(),
                               start=np.zeros(3), straight_length=7.0, goal=np.zeros(3))
        assert body_distance(blob, trajectory_pose(held.points[0])) >= 0.6 - 1e-6
        trajectories = client.count('trajectory')
        client.obstacles_pub.publish(MarkerArray(markers=[Marker(action=Marker.DELETEALL)]))
        assert client.wait('trajectory', trajectories, lambda m: len(m.points) > 1,
                           timeout=2 * TIMEOUT) is not None
        assert wait_until(lambda: arm.state == ex.DONE, 3 * TIMEOUT)
        assert wait_until(planner._stream_timer.is_canceled)
        assert client.count('setpoints') == 0
