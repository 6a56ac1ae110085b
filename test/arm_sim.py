"""
A simulated follow-the-leader arm that plays the planner's setpoints over DDS.

Run as a process beside the ``planner`` executable (``python test/arm_sim.py --log
run.json --seed 3 --events 4``), or through :func:`run_scenario`, which starts both and
returns the log. The sim:

* subscribes to ``joint_setpoints`` (base_feed and the yaw/pitch of Eq. 1) and plays each
  one: the joint positions are ``follow.forward_kinematics`` of it (an ideal controller);
* optionally publishes the feedback sensor_msgs/JointState (joint ``base_feed``), the
  played feed of ``--feedback-lag`` seconds ago, and stops it ``--feedback-stop`` seconds
  after the motion started;
* at seeded random moments publishes a SPHERE marker or a PointCloud2 blob on the current
  ``planned_path`` ahead of the played tip (``--events``), or a sphere on the goal
  (``--goal-obstacle``); when the planner holds, it removes the obstacles again after
  ``--hold-time`` seconds, so that the motion resumes;
* before the motion (``--idle-probes``, with ``execution.auto_start`` false) measures the
  idle replanning latency with obstacles of the same kind, then calls ``~/resume``;
* records every setpoint, the played joints, every path, trajectory and planner status and
  every obstacle it published to a JSON log (:func:`load_log` reads it back).

The geometry helpers (arc length along a path, a point at an arc length, the arc of a point
on the path) are plain numpy and used by the checks too.
"""

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from typing import Dict, List, Optional, Sequence, Tuple

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from mpemda_ros import conversions, follow
from mpemda_ros.node import LATCHED_QOS, STREAM_QOS
from nav_msgs.msg import Path
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState, PointCloud2
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

#: Planner node name and its status prefix on /diagnostics (no namespace).
PLANNER = '/mpemda_planner'
STATUS_PREFIX = 'mpemda_planner:'
#: Where a cleared cloud goes: a sensor dropout keeps the last cloud, so a cloud is
#: "removed" by replacing it with one point far behind the arm's initial pose.
FAR_POINT = (-100.0, 0.0, 0.0)
#: The tip is at the goal within this distance (m).
GOAL_TOLERANCE = 1e-3


# ---------------------------------------------------------------------------------------
# Geometry on a path (pure numpy)
# ---------------------------------------------------------------------------------------

def arc_lengths(path: np.ndarray) -> np.ndarray:
    """Return the cumulative arc length at every vertex of a polyline (K,)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def point_at_arc(path: np.ndarray, s: float) -> np.ndarray:
    """Return the point of a polyline at arc length ``s`` from its first vertex (clipped)."""
    arcs = arc_lengths(path)
    s = float(np.clip(s, 0.0, arcs[-1]))
    k = int(np.clip(np.searchsorted(arcs, s, side='right') - 1, 0, len(path) - 2))
    span = arcs[k + 1] - arcs[k]
    u = 0.0 if span <= 0 else (s - arcs[k]) / span
    return path[k] + u * (path[k + 1] - path[k])


def project_to_path(path: np.ndarray, point: np.ndarray) -> Tuple[float, float]:
    """
    Return (arc length, distance) of the point of a polyline nearest to ``point``.

    Ties go to the smallest arc length (the first pass of the path near the point).
    """
    a, b = path[:-1], path[1:]
    d = b - a
    dd = np.einsum('ij,ij->i', d, d)
    with np.errstate(invalid='ignore', divide='ignore'):
        u = np.where(dd > 0, np.einsum('ij,ij->i', point - a, d) / dd, 0.0)
    u = np.clip(u, 0.0, 1.0)
    foot = a + u[:, None] * d
    dist = np.linalg.norm(point - foot, axis=1)
    k = int(np.argmin(dist))
    return float(arc_lengths(path)[k] + u[k] * math.sqrt(dd[k])), float(dist[k])


def path_tangent(path: np.ndarray, s: float) -> np.ndarray:
    """Return the unit direction of a polyline at arc length ``s``."""
    arcs = arc_lengths(path)
    k = int(np.clip(np.searchsorted(arcs, s, side='right') - 1, 0, len(path) - 2))
    while k < len(path) - 2 and arcs[k + 1] - arcs[k] <= 0:
        k += 1
    d = path[k + 1] - path[k]
    return d / np.linalg.norm(d)


def sphere_blob(center: Sequence[float], radius: float, count: int) -> np.ndarray:
    """Return ``count`` points on a sphere (a Fibonacci lattice), shape (count, 3)."""
    k = np.arange(count) + 0.5
    z = 1.0 - 2.0 * k / count
    phi = math.pi * (1.0 + math.sqrt(5.0)) * k
    rho = np.sqrt(1.0 - z * z)
    unit = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
    return np.asarray(center, dtype=float) + radius * unit


# ---------------------------------------------------------------------------------------
# The log
# ---------------------------------------------------------------------------------------

def load_log(filename: str) -> dict:
    """
    Return a sim log with numpy arrays.

    Keys: ``options``, ``names`` (joint names), ``setpoints`` (list of dicts t, stamp,
    positions (1+2N,), joints (N+1, 3)), ``paths`` (t, stamp, points (K, 3)),
    ``trajectories`` (t, first (1+2N,), points count), ``diagnostics`` (t, level, message,
    values), ``events`` (dicts: t, kind, obstacle, removed, ...), ``idle`` (dicts),
    ``feedback`` (t, feed), ``marks`` (name -> t).
    """
    with open(filename) as fh:
        log = json.load(fh)
    for sp in log['setpoints']:
        sp['positions'] = np.asarray(sp['positions'])
        sp['joints'] = np.asarray(sp['joints'])
    for p in log['paths']:
        p['points'] = np.asarray(p['points'])
    for e in log['events'] + log['idle']:
        if e['obstacle'].get('points') is not None:
            e['obstacle']['points'] = np.asarray(e['obstacle']['points'])
        e['obstacle']['center'] = np.asarray(e['obstacle']['center'])
    return log


def blocked_status(log: dict, t: float) -> Optional[dict]:
    """Return the first planner status at or after ``t`` that says holding or retracting."""
    for d in log['diagnostics']:
        if d['t'] >= t and d['message'].startswith(('holding: ', 'retracting: ')):
            return d
    return None


def goal_reached(log: dict, t: float) -> Optional[float]:
    """Return the time of the first setpoint after ``t`` with the tip on the goal, or None."""
    goal = log['paths'][-1]['points'][-1]
    for sp in log['setpoints']:
        if sp['t'] >= t and np.linalg.norm(sp['joints'][-1] - goal) <= GOAL_TOLERANCE:
            return sp['t']
    return None


def event_outcome(log: dict, event: dict) -> Tuple[str, Optional[dict]]:
    """
    Return how an event ended: ('goal' | 'holding' | 'retracting' | 'open', status).

    The first, after the event, of the tip reaching the goal and a hold or retract that
    persisted: the planner's last status before the sim removed the obstacles (or before
    the log ends) says holding or retracting; that status (its message has the reason) is
    returned with it. A hold that the planner ends by itself with a new path is not an end.
    'open' when neither came before the log ends.
    """
    t = event['t']
    reached = goal_reached(log, t)
    removals = sorted({e['removed'] for e in log['events']
                       if e.get('removed') is not None and e['removed'] >= t})
    for until in removals + [math.inf]:
        if reached is not None and reached < until:
            return 'goal', None
        states = [d for d in log['diagnostics'] if t <= d['t'] <= until and
                  'execution' in d['values']]
        if states and states[-1]['message'].startswith(('holding: ', 'retracting: ')):
            return states[-1]['message'].split(':')[0], states[-1]
    return 'open', None


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(type(value))


# ---------------------------------------------------------------------------------------
# The sim node
# ---------------------------------------------------------------------------------------

def parser() -> argparse.ArgumentParser:
    """Return the command line of the sim."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('--log', required=True, help='JSON log to write')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--num-links', type=int, default=8)
    p.add_argument('--link-length', type=float, default=2.0)
    p.add_argument('--start', type=float, nargs=3, default=[0.0, 0.0, 0.0])
    p.add_argument('--feed-speed', type=float, required=True)
    p.add_argument('--stop-distance', type=float, required=True,
                   help='feed_speed * (time_budget + execution.margin), m')
    p.add_argument('--straight-length', type=float, default=7.0)
    p.add_argument('--clearance', type=float, default=0.6)
    p.add_argument('--inflation', type=float, default=0.1, help="the planner's cloud.inflation")
    p.add_argument('--events', type=int, default=0, help='obstacles ahead of the tip')
    p.add_argument('--kinds', default='marker,cloud', help='obstacle kinds to draw from')
    p.add_argument('--ahead', type=float, nargs=2, default=[0.6, 3.0],
                   help='range of the distance ahead, as multiples of the stop distance')
    p.add_argument('--radius', type=float, nargs=2, default=[0.3, 0.7])
    p.add_argument('--gap', type=float, nargs=2, default=[0.2, 1.2],
                   help='seconds between the answer to one event and the next event')
    p.add_argument('--goal-obstacle', action='store_true', help='a sphere on the goal')
    p.add_argument('--hold-time', type=float, default=1.5,
                   help='seconds a hold is watched before the obstacles are removed')
    p.add_argument('--idle-probes', type=int, default=0)
    p.add_argument('--resume', action='store_true', help='call ~/resume before the motion')
    p.add_argument('--feedback-topic', default='')
    p.add_argument('--feedback-lag', type=float, default=0.0)
    p.add_argument('--feedback-stop', type=float, default=-1.0,
                   help='stop the feedback this long after the motion started (< 0: never)')
    p.add_argument('--feedback-restart', type=float, default=-1.0,
                   help='publish the feedback again this long after it stopped (< 0: never)')
    p.add_argument('--timeout', type=float, default=60.0, help='the whole run, s')
    p.add_argument('--startup-timeout', type=float, default=30.0)
    p.add_argument('--frame', default='world')
    return p


class ArmSim:
    """The sim node: plays setpoints, publishes obstacles and feedback, records the log."""

    def __init__(self, opts: argparse.Namespace) -> None:
        self.opts = opts
        self.rng = np.random.default_rng(opts.seed)
        self.t0 = time.monotonic()
        self.cond = threading.Condition()
        self.log: Dict[str, object] = {
            'options': vars(opts), 'names': None, 'setpoints': [], 'paths': [],
            'trajectories': [], 'diagnostics': [], 'events': [], 'idle': [], 'feedback': [],
            'marks': {}}
        self.markers: Dict[int, dict] = {}    # active marker obstacles by id
        self.blobs: Dict[int, dict] = {}      # active cloud obstacles by event id
        self.feedback_on = bool(opts.feedback_topic)
        self.cloud_sent = False
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        n = self.node = rclpy.create_node('mpemda_arm_sim', context=self.context)
        n.create_subscription(JointState, 'joint_setpoints', self._on_setpoint, STREAM_QOS)
        n.create_subscription(Path, 'planned_path', self._on_path, LATCHED_QOS)
        n.create_subscription(JointTrajectory, 'joint_trajectory', self._on_trajectory,
                              LATCHED_QOS)
        n.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 50)
        self.pub_obstacles = n.create_publisher(MarkerArray, 'obstacles', LATCHED_QOS)
        self.pub_cloud = n.create_publisher(PointCloud2, 'obstacle_cloud',
                                            qos_profile_sensor_data)
        self.pub_goal = n.create_publisher(PoseStamped, 'goal_pose', 1)
        self.hold_client = n.create_client(Trigger, PLANNER + '/hold')
        self.resume_client = n.create_client(Trigger, PLANNER + '/resume')
        self.replan_client = n.create_client(Trigger, PLANNER + '/replan')
        if opts.feedback_topic:
            self.pub_feedback = n.create_publisher(JointState, opts.feedback_topic, STREAM_QOS)
            n.create_timer(0.02, self._on_feedback_timer)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    # --- recording -----------------------------------------------------------------------

    def now(self) -> float:
        """Return the sim's clock: seconds since it started (monotonic)."""
        return time.monotonic() - self.t0

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: B902  the context shut down under the executor
            pass

    def _on_setpoint(self, msg) -> None:
        t = self.now()
        names = list(msg.name)
        pos = np.asarray(msg.position, dtype=float)
        n = self.opts.num_links
        if self.log['names'] is None:
            self.log['names'] = names
        index = {name: k for k, name in enumerate(names)}
        base = pos[index['base_feed']]
        alpha = np.array([pos[index['link%d_yaw' % i]] for i in range(1, n + 1)])
        theta = np.array([pos[index['link%d_pitch' % i]] for i in range(1, n + 1)])
        joints = follow.forward_kinematics([base], alpha[None], theta[None],
                                           self.opts.link_length, self.opts.start)[0]
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self.cond:
            self.log['setpoints'].append({'t': t, 'stamp': stamp, 'positions': pos,
                                          'joints': joints})
            self.cond.notify_all()

    def _on_path(self, msg) -> None:
        t = self.now()
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self.cond:
            self.log['paths'].append({'t': t, 'stamp': stamp,
                                      'points': conversions.path_from_msg(msg)})
            self.cond.notify_all()

    def _on_trajectory(self, msg) -> None:
        t = self.now()
        first = list(msg.points[0].positions) if msg.points else []
        with self.cond:
            self.log['trajectories'].append({'t': t, 'first': first,
                                             'points': len(msg.points)})
            self.cond.notify_all()

    def _on_diagnostics(self, msg) -> None:
        t = self.now()
        for status in msg.status:
            if not status.name.startswith(STATUS_PREFIX):
                continue
            values = {kv.key: kv.value for kv in status.values}
            level = int.from_bytes(status.level, 'little') if isinstance(
                status.level, bytes) else int(status.level)
            with self.cond:
                self.log['diagnostics'].append({'t': t, 'level': level,
                                                'message': status.message,
                                                'values': values})
                self.cond.notify_all()

    def _on_feedback_timer(self) -> None:
        if not self.feedback_on:
            return
        t = self.now()
        with self.cond:
            played = [sp for sp in self.log['setpoints'][-200:]
                      if sp['t'] <= t - self.opts.feedback_lag]
            # Before the first setpoint the arm is in its initial pose, straight behind
            # the start point (base_feed = start_x - N L).
            feed = float(played[-1]['positions'][0]) if played else \
                self.opts.start[0] - self.opts.num_links * self.opts.link_length
            self.log['feedback'].append({'t': t, 'feed': feed})
        msg = JointState(name=['base_feed'], position=[feed])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub_feedback.publish(msg)

    # --- state ---------------------------------------------------------------------------

    def latest(self) -> Tuple[Optional[dict], Optional[dict]]:
        """Return the newest (setpoint, path) records."""
        with self.cond:
            sp = self.log['setpoints'][-1] if self.log['setpoints'] else None
            path = self.log['paths'][-1] if self.log['paths'] else None
            return sp, path

    def wait(self, predicate, timeout: float) -> bool:
        """Wait until ``predicate()`` (called under the lock) holds; return whether it did."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(min(left, 0.05))
            return True

    def mark(self, name: str) -> None:
        """Record the moment of a scenario step."""
        self.log['marks'][name] = self.now()

    def at_goal(self) -> bool:
        """Return whether the played tip is on the end of the newest path."""
        sp, path = self.latest()
        return sp is not None and path is not None and float(np.linalg.norm(
            sp['joints'][-1] - path['points'][-1])) <= GOAL_TOLERANCE

    def execution(self) -> str:
        """Return the newest ``execution`` value on /diagnostics ('' without one)."""
        for d in reversed(self.log['diagnostics']):
            if 'execution' in d['values']:
                return d['values']['execution']
        return ''

    def blocked_since(self, t: float) -> Optional[dict]:
        """Return the first status after ``t`` that says holding or retracting."""
        for d in self.log['diagnostics']:
            if d['t'] >= t and d['message'].startswith(('holding: ', 'retracting: ')):
                return d
        return None

    def moving(self) -> bool:
        """Return whether the played feed changed over the last three setpoints."""
        sps = self.log['setpoints'][-3:]
        return len(sps) == 3 and len({float(sp['positions'][0]) for sp in sps}) > 1

    # --- obstacles -----------------------------------------------------------------------

    def publish_obstacles(self) -> None:
        """Publish the whole active marker set (DELETEALL first) and the whole cloud."""
        header_stamp = self.node.get_clock().now().to_msg()
        clear = Marker(action=Marker.DELETEALL)
        clear.header.frame_id = self.opts.frame
        markers = [clear]
        for mid, ob in sorted(self.markers.items()):
            m = Marker(ns='arm_sim', id=mid, type=Marker.SPHERE, action=Marker.ADD)
            m.header.frame_id = self.opts.frame
            m.header.stamp = header_stamp
            m.pose.position.x, m.pose.position.y, m.pose.position.z = (
                float(v) for v in ob['center'])
            m.pose.orientation.w = 1.0
            m.scale.x = m.scale.y = m.scale.z = 2.0 * ob['radius']
            m.color.r = m.color.a = 1.0
            markers.append(m)
        self.pub_obstacles.publish(MarkerArray(markers=markers))
        points = [ob['points'] for _, ob in sorted(self.blobs.items())]
        if not points and not self.cloud_sent:
            return          # no cloud yet: a marker-only run sends none
        cloud = np.concatenate(points) if points else np.array([FAR_POINT])
        self.pub_cloud.publish(conversions.xyz_to_pointcloud2(cloud, self.opts.frame,
                                                              header_stamp))
        self.cloud_sent = True

    def add_obstacle(self, event: dict) -> None:
        """Make an event's obstacle active and publish the new set."""
        ob = event['obstacle']
        if event['kind'] == 'cloud':
            self.blobs[event['id']] = ob
        else:
            self.markers[event['id']] = ob
        self.publish_obstacles()

    def clear_obstacles(self) -> None:
        """Remove every active obstacle; record when each event's obstacle left."""
        t = self.now()
        for e in self.log['events']:
            if e.get('removed') is None:
                e['removed'] = t
        self.markers.clear()
        self.blobs.clear()
        self.publish_obstacles()

    def make_obstacle(self, kind: str, center: np.ndarray, radius: float) -> dict:
        """Return an obstacle record: a sphere, or a blob of points (inflated by the node)."""
        ob = {'type': 'sphere', 'center': center, 'radius': radius, 'points': None,
              'inflation': 0.0}
        if kind == 'cloud':
            core = max(radius - self.opts.inflation, 0.05)
            ob.update(type='cloud', points=sphere_blob(center, core, 200),
                      inflation=self.opts.inflation)
        return ob

    def place_ahead(self, ratio: float, radius: float) -> Optional[Tuple[np.ndarray, dict]]:
        """
        Return the centre of a sphere ``ratio`` stop distances ahead of the tip, and where.

        The centre is on the current path, pushed sideways by up to half the radius; None
        when the path left ahead of the tip is too short.
        """
        sp, path = self.latest()
        if sp is None or path is None:
            return None
        points = path['points']
        s_tip, _ = project_to_path(points, sp['joints'][-1])
        total = arc_lengths(points)[-1]
        ahead = ratio * self.opts.stop_distance
        # Keep the goal clear of the obstacle and its clearance (a blocked goal is its own
        # case).
        room = total - s_tip - radius - self.opts.clearance - 0.3
        if room < 0.5 * self.opts.stop_distance:
            return None
        # Beyond the straight feed with its clearance: the rail cannot go around.
        first = self.opts.straight_length + radius + self.opts.clearance + 0.2
        ahead = min(max(ahead, first - s_tip), room)
        if ahead <= 0.0 or s_tip + ahead < first:
            return None
        s = s_tip + ahead
        centre = point_at_arc(points, s)
        tangent = path_tangent(points, s)
        side = np.cross(tangent, self.rng.normal(size=3))
        side /= np.linalg.norm(side)
        centre = centre + side * self.rng.uniform(0.0, 0.5 * radius)
        return centre, {'tip_arc': s_tip, 'ahead': ahead, 'path_index': len(
            self.log['paths']) - 1}

    # --- scenario ------------------------------------------------------------------------

    def call(self, client, timeout: float = 3.0) -> Optional[object]:
        """Call a Trigger service; return the response or None when it is not there."""
        if not client.wait_for_service(timeout_sec=timeout):
            return None
        future = client.call_async(Trigger.Request())
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        return future.result() if done.wait(timeout) else None

    def wait_startup(self) -> bool:
        """
        Wait until the planner listens and its first path is here.

        A first plan that fails within a short ``time_budget`` (a cold process on a loaded
        machine) is asked for again through ``~/replan`` every 5 s.
        """
        deadline = time.monotonic() + self.opts.startup_timeout
        retry = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            if self.pub_obstacles.get_subscription_count() and \
                    self.pub_cloud.get_subscription_count() and self.log['paths']:
                return True
            if time.monotonic() > retry:
                self.log.setdefault('replans', []).append(self.now())
                self.call(self.replan_client, 1.0)
                retry = time.monotonic() + 5.0
            time.sleep(0.05)
        return False

    def idle_probes(self) -> None:
        """Measure the idle replanning latency: obstacles on the path with the arm at rest."""
        for k in range(self.opts.idle_probes):
            _, path = self.latest()
            points = path['points']
            arcs = arc_lengths(points)
            kind = self._kind()
            radius = float(self.rng.uniform(*self.opts.radius))
            # In the planned part, away from the knee and the goal.
            s = float(self.rng.uniform(arcs[-1] * 0.45, arcs[-1] * 0.75))
            centre = point_at_arc(points, s)
            ob = self.make_obstacle(kind, centre, radius)
            before = len(self.log['paths'])
            probe = {'id': 1000 + k, 'kind': kind, 'obstacle': ob, 't': self.now()}
            if kind == 'cloud':
                self.blobs[probe['id']] = ob
            else:
                self.markers[probe['id']] = ob
            self.publish_obstacles()
            got = self.wait(lambda: len(self.log['paths']) > before, 10.0)
            probe['new_path'] = self.log['paths'][before]['t'] if got else None
            self.log['idle'].append(probe)
            self.markers.clear()
            self.blobs.clear()
            self.publish_obstacles()
            time.sleep(0.5)

    def _kind(self) -> str:
        kinds = [k for k in self.opts.kinds.split(',') if k]
        return kinds[int(self.rng.integers(len(kinds)))]

    def wait_motion(self, timeout: float = 10.0) -> bool:
        """Wait until the played feed changes."""
        return self.wait(self.moving, timeout)

    def resolve(self, event: dict, timeout: float) -> None:
        """Wait for the planner's answer to an event: a new path, a hold or the goal."""
        before = event['paths_before']
        t = event['t']

        def answered():
            return (len(self.log['paths']) > before or self.blocked_since(t) is not None
                    or self.at_goal())

        self.wait(answered, timeout)
        if len(self.log['paths']) > before:
            event['new_path'] = self.log['paths'][before]['t']
        blocked = self.blocked_since(t)
        if blocked is not None:
            event['blocked'] = blocked['t']

    def after_block(self, event: dict) -> None:
        """Watch a hold for ``--hold-time`` s, then remove the obstacles and wait to resume."""
        time.sleep(self.opts.hold_time)
        before = event['paths_before']
        if event['new_path'] is None and len(self.log['paths']) > before:
            # The planner found a continuation while the arm held.
            event['new_path'] = self.log['paths'][before]['t']
        self.clear_obstacles()
        self.wait(self.moving, 5.0)

    def events(self, deadline: float) -> None:
        """Publish ``--events`` obstacles ahead of the tip, one answered after the other."""
        done = 0
        while done < self.opts.events and time.monotonic() < deadline:
            time.sleep(float(self.rng.uniform(*self.opts.gap)))
            if self.at_goal():
                break
            radius = float(self.rng.uniform(*self.opts.radius))
            ratio = float(self.rng.uniform(*self.opts.ahead))
            kind = self._kind()
            placed = self.place_ahead(ratio, radius)
            if placed is None:
                break
            centre, info = placed
            event = dict(info, id=done, kind=kind, obstacle=self.make_obstacle(
                kind, centre, radius), t=self.now(), paths_before=len(self.log['paths']),
                removed=None, new_path=None, blocked=None)
            self.log['events'].append(event)
            self.add_obstacle(event)
            done += 1
            self.resolve(event, 8.0)
            if event['blocked'] is not None:
                self.after_block(event)

    def goal_obstacle(self) -> None:
        """Put a sphere on the goal mid-motion; after the hold is watched, take it away."""
        sp, path = self.latest()
        points = path['points']
        s_tip, _ = project_to_path(points, sp['joints'][-1])
        total = arc_lengths(points)[-1]
        event = {'id': 500, 'kind': 'marker', 'goal': True,
                 'obstacle': self.make_obstacle('marker', points[-1].copy(), 0.5),
                 't': self.now(), 'paths_before': len(self.log['paths']), 'tip_arc': s_tip,
                 'ahead': total - s_tip, 'path_index': len(self.log['paths']) - 1,
                 'removed': None, 'new_path': None, 'blocked': None}
        self.log['events'].append(event)
        self.add_obstacle(event)
        self.resolve(event, 8.0)
        if event['blocked'] is not None:
            self.after_block(event)

    def run(self) -> int:
        """Run the scenario; return the exit code (0, or 2 when the planner never came)."""
        opts = self.opts
        deadline = time.monotonic() + opts.timeout
        if not self.wait_startup():
            self.mark('no_planner')
            return 2
        self.mark('startup')
        if opts.idle_probes:
            self.idle_probes()
        if opts.resume:
            self.log['resume'] = self.call(self.resume_client) is not None
        self.wait_motion()
        self.mark('motion')
        if opts.feedback_stop >= 0:
            threading.Thread(target=self._feedback_schedule, daemon=True).start()
        if opts.events:
            self.events(deadline)
        if opts.goal_obstacle:
            # Somewhere in the first half of what is left of the motion.
            time.sleep(float(self.rng.uniform(0.5, 1.5)))
            self.goal_obstacle()
        # Then to the goal; a feedback that stops for good holds the arm where it is.
        stopped_for_good = opts.feedback_stop >= 0 and opts.feedback_restart < 0
        self.wait(self.at_goal, 3.0 if stopped_for_good else max(
            0.0, deadline - time.monotonic()))
        self.mark('end')
        time.sleep(0.5)   # the last statuses
        return 0

    def _feedback_schedule(self) -> None:
        time.sleep(self.opts.feedback_stop)
        self.feedback_on = False
        self.mark('feedback_stop')
        if self.opts.feedback_restart >= 0:
            time.sleep(self.opts.feedback_restart)
            self.feedback_on = True
            self.mark('feedback_restart')

    def write(self) -> None:
        """Write the JSON log."""
        with self.cond:
            text = json.dumps(self.log, default=_jsonable)
        with open(self.opts.log, 'w') as fh:
            fh.write(text)


def main(argv: Optional[List[str]] = None) -> int:
    """Run the sim with a command line; write the log; return the exit code."""
    opts = parser().parse_args(argv)
    sim = ArmSim(opts)
    try:
        code = sim.run()
    finally:
        sim.write()
    sys.stdout.flush()
    # As the planner does: skip the slow (and, with the spin thread, crash-prone)
    # finalisation of rclpy and the DDS library once the log is written.
    os._exit(code)


# ---------------------------------------------------------------------------------------
# A run: the planner and the sim as processes
# ---------------------------------------------------------------------------------------

def _parameter_args(params: Dict[str, object]) -> List[str]:
    args = []
    for name, value in params.items():
        if isinstance(value, bool):
            value = 'true' if value else 'false'
        elif isinstance(value, (list, tuple)):
            value = '[%s]' % ','.join(repr(float(v)) for v in value)
        args += ['-p', '%s:=%s' % (name, value)]
    return args


def run_scenario(planner: str, params: Dict[str, object], sim_args: Sequence[str],
                 timeout: float = 120.0) -> Tuple[dict, str]:
    """
    Run the sim, then the ``planner`` executable with ``params``; return (log, planner output).

    The sim starts first so that it hears the very first setpoint. The planner is stopped
    with SIGINT once the sim has written its log. The run's directory (the JSON log and the
    planner's output) is removed afterwards unless ARM_SIM_KEEP is set.
    """
    tmp = tempfile.mkdtemp(prefix='arm_sim_')
    log_file = os.path.join(tmp, 'log.json')
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    sim = subprocess.Popen([sys.executable, os.path.abspath(__file__), '--log', log_file]
                           + list(sim_args), env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True)
    out_file = open(os.path.join(tmp, 'planner.log'), 'w+')
    node = subprocess.Popen([planner, '--ros-args'] + _parameter_args(params), env=env,
                            cwd=tmp, stdout=out_file, stderr=subprocess.STDOUT, text=True)
    try:
        sim_out, _ = sim.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        sim.kill()
        sim_out, _ = sim.communicate()
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGINT)
            try:
                node.wait(5.0)
            except subprocess.TimeoutExpired:
                node.kill()
                node.wait()
    out_file.seek(0)
    output = out_file.read() + '\n--- sim ---\n' + (sim_out or '')
    out_file.close()
    if not os.path.exists(log_file):
        raise RuntimeError('the sim wrote no log (exit %s):\n%s' % (sim.returncode, output))
    log = load_log(log_file)
    if not os.environ.get('ARM_SIM_KEEP'):
        shutil.rmtree(tmp, ignore_errors=True)
    return log, output


if __name__ == '__main__':
    sys.exit(main())
