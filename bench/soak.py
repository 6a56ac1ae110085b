"""
Soak and shutdown runs of the planner node in its own process.

Soak: the console script ``planner`` runs in a child process; this process loads it from
another DDS participant with obstacle updates at 50 Hz (a sphere moving beside the path),
goal changes at 5 Hz (cycling through reachable goals) and parameter changes at 1 Hz
(``n`` alternating 1.4 / 1.5). It records every published path and plan status, samples
the child's RSS every second and reports:

* crashes: the child must stay alive and exit with code 0 and no traceback on SIGINT;
* RSS growth after warm-up: median RSS of the last 10 s minus that of the 10 s after the
  warm-up (``warmup_s``);
* staleness: every published plan answers an input no older than the newest one at
  planning start. The node stamps each path with the stamp of the newest input it planned
  with and reports ``plan_input_seq``, ``plan_goal_stamp_ns`` and
  ``plan_planning_started_ns`` on /diagnostics (docs/interface.md). Checked here against
  what this process sent: (a) the path ends at the goal this process sent with that goal
  stamp; (b) in the order of planning start, goal stamps and input sequence numbers never
  decrease (a plan that started after another one answers nothing older); (c) the goal
  answered is no older than the newest goal sent ``allowance_s`` (1 s) before planning
  start (this bounds the DDS delivery time);
* latency: goal_pose stamp -> planned_path received, for the plans that answer a goal,
  and the node's planning time, as p50 / p95 / max.

Shutdown: ``--shutdown N`` starts the node N times and stops it with SIGINT or SIGTERM
(alternating) while planning (AUTO over a fine n grid), streaming or idle (cycling); each
stop must end the process within one second with exit code 0 and no traceback.

Usage (from the repository root, venv active, package installed by scripts/bootstrap.sh)::

    python bench/soak.py --minutes 10          # writes bench/results/soak.json
    python bench/soak.py --shutdown 100        # writes bench/results/shutdown.json
"""

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from mpemda_ros import node as node_mod
from nav_msgs.msg import Path
import numpy as np
import psutil
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, 'bench', 'results')
NODE = 'mpemda_planner'
#: Goals cycled at 5 Hz; each is reachable with ES3 for n = 1.4 and 1.5.
GOALS = ([20.0, 0.0, 0.0], [19.0, 0.5, 0.5], [20.0, 0.5, 0.0], [19.0, 0.0, 0.0],
         [19.5, 0.0, 0.5], [20.0, 0.0, 0.5], [19.5, 0.5, 0.0], [20.0, -0.5, 0.0])
N_VALUES = (1.4, 1.5)
# The QoS of the contract, as the node defines it.
LATCHED = node_mod.LATCHED_QOS
RELIABLE_1 = node_mod.GOAL_QOS


#: The planner executable to start; None: the console script of this environment.
EXECUTABLE = [None]


def planner_executable():
    """Return the planner executable: ``--executable``, else this environment's ``planner``."""
    if EXECUTABLE[0]:
        return EXECUTABLE[0]
    candidate = os.path.join(os.path.dirname(sys.executable), 'planner')
    return candidate if os.path.exists(candidate) else shutil.which('planner')


def child_env(domain_id):
    """Return the environment of a node process on ``domain_id``, discovery on localhost."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONUNBUFFERED='1')
    return env


class NodeProcess:
    """The console script ``planner`` in a child process; its output goes to a file."""

    def __init__(self, args, domain_id):
        executable = planner_executable()
        if executable is None:
            raise RuntimeError('console script planner not installed (scripts/bootstrap.sh)')
        self.log = tempfile.TemporaryFile(mode='w+')
        self.process = subprocess.Popen([executable] + list(args), cwd=tempfile.gettempdir(),
                                        stdout=self.log, stderr=subprocess.STDOUT,
                                        env=child_env(domain_id))

    def output(self):
        """Return everything the process wrote so far."""
        self.log.flush()
        self.log.seek(0)
        text = self.log.read()
        self.log.seek(0, os.SEEK_END)
        return text

    def stop(self, signum, timeout=5.0):
        """Send ``signum``; return (exit code or None, seconds to exit)."""
        started = time.monotonic()
        self.process.send_signal(signum)
        try:
            code = self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return None, time.monotonic() - started
        return code, time.monotonic() - started

    def kill(self):
        """Kill the process if it still runs."""
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def percentiles(values):
    """Return {'n', 'p50', 'p95', 'max'} of a list of numbers (None when empty)."""
    if not values:
        return {'n': 0, 'p50': None, 'p95': None, 'max': None}
    a = np.asarray(values, float)
    return {'n': int(a.size), 'p50': float(np.percentile(a, 50)),
            'p95': float(np.percentile(a, 95)), 'max': float(a.max())}


def _stamp_ns(stamp):
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _values(msg):
    if not msg.status or not msg.status[0].name.startswith(NODE):
        return None
    return {kv.key: kv.value for kv in msg.status[0].values}


class Context:
    """A private rclpy context with one executor spinning in a background thread."""

    def __init__(self, domain_id):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(domain_id))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def node(self, name, namespace=''):
        """Create a node in this context and add it to the executor."""
        node = rclpy.create_node(name, context=self.context, namespace=namespace)
        self.executor.add_node(node)
        return node

    def remove(self, node):
        """Remove a node from the executor and destroy it."""
        self.executor.remove_node(node)
        node.destroy_node()

    def close(self):
        """Shut the executor and the context down."""
        self.executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown(context=self.context)
        self.thread.join(2.0)


class LoadClient:
    """Drives the node (obstacles 50 Hz, goals 5 Hz, parameters 1 Hz) and records it."""

    def __init__(self, ctx, namespace=''):
        self.node = ctx.node('mpemda_soak_client', namespace)
        self.lock = threading.Lock()
        self.goals = []        # (stamp_ns, goal)
        self.obstacles = 0
        self.param_results = []
        self.paths = []        # (received_ns, stamp_ns, end point)
        self.plans = {}        # plan_input_seq -> diagnostics values of the published plan
        self.errors = []       # ERROR statuses
        n = self.node
        self.goal_pub = n.create_publisher(PoseStamped, 'goal_pose', RELIABLE_1)
        self.obstacles_pub = n.create_publisher(MarkerArray, 'obstacles', LATCHED)
        n.create_subscription(Path, 'planned_path', self._on_path, LATCHED)
        n.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 50)
        prefix = namespace.rstrip('/') + '/' if namespace else '/'
        self.set_client = n.create_client(SetParameters, '%s%s/set_parameters'
                                          % (prefix, NODE))
        self._timers = []
        self._goal_index = 0
        self._n_index = 0
        self._obstacle_phase = 0.0

    def now_ns(self):
        """Return the client's clock (system time, as the node's) in nanoseconds."""
        return self.node.get_clock().now().nanoseconds

    def _on_path(self, msg):
        end = [p.pose.position for p in msg.poses[-1:]]
        point = [end[0].x, end[0].y, end[0].z] if end else None
        with self.lock:
            self.paths.append((self.now_ns(), _stamp_ns(msg.header.stamp), point))

    def _on_diagnostics(self, msg):
        values = _values(msg)
        if values is None:
            return
        with self.lock:
            if msg.status[0].level == 2:
                self.errors.append(msg.status[0].message)
            if values.get('plan_input_seq'):
                seq = int(values['plan_input_seq'])
                if seq not in self.plans and msg.status[0].message == 'SUCCEEDED':
                    self.plans[seq] = values

    def matched(self, timeout):
        """Wait until the node's goal subscription and parameter service are found."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.goal_pub.get_subscription_count() and self.set_client.service_is_ready():
                return True
            time.sleep(0.05)
        return False

    def start(self, obstacle_hz=50.0, goal_hz=5.0, param_hz=1.0):
        """Start the load timers."""
        self._timers = [self.node.create_timer(1.0 / obstacle_hz, self.send_obstacles),
                        self.node.create_timer(1.0 / goal_hz, self.send_goal),
                        self.node.create_timer(1.0 / param_hz, self.send_parameter)]

    def stop(self):
        """Stop the load timers."""
        for timer in self._timers:
            self.node.destroy_timer(timer)
        self._timers = []

    def send_obstacles(self):
        """Publish one sphere marker moving on a circle beside the path (never on it)."""
        self._obstacle_phase += 0.02
        stamp = self.now_ns()
        header = Header(frame_id='world')
        header.stamp.sec, header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        m = Marker(header=header, ns='soak', id=1, type=Marker.SPHERE, action=Marker.ADD)
        m.pose.position.x = 4.0 + 0.5 * np.cos(self._obstacle_phase)
        m.pose.position.y = 4.5 + 0.5 * np.sin(self._obstacle_phase)
        m.pose.position.z = 3.0
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = 0.6
        self.obstacles_pub.publish(MarkerArray(markers=[m]))
        self.obstacles += 1

    def send_goal(self):
        """Publish the next goal of GOALS, stamped with the send time."""
        goal = GOALS[self._goal_index % len(GOALS)]
        self._goal_index += 1
        stamp = self.now_ns()
        msg = PoseStamped(header=Header(frame_id='world'))
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = goal
        msg.pose.orientation.w = 1.0
        with self.lock:
            self.goals.append((stamp, list(goal)))
        self.goal_pub.publish(msg)

    def send_parameter(self):
        """Set ``n`` to the next value of N_VALUES (asynchronously)."""
        value = N_VALUES[self._n_index % len(N_VALUES)]
        self._n_index += 1
        request = SetParameters.Request(parameters=[Parameter(
            name='n', value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                           double_value=value))])
        future = self.set_client.call_async(request)

        def done(f):
            with self.lock:
                self.param_results.append(bool(f.result() and f.result().results[0].successful))
        future.add_done_callback(done)


def check_staleness(goals, paths, plans, allowance_s=1.0):
    """
    Check that every published plan answers inputs no older than the newest at its start.

    Parameters
    ----------
    goals : list of (stamp_ns, goal)
        Every goal sent, in sending order (stamps increase).
    paths : list of (received_ns, stamp_ns, end point)
        Every planned_path received.
    plans : dict
        plan_input_seq -> diagnostics values of each published plan.
    allowance_s : float
        Bound on the DDS delivery time of a goal for check (c).

    Returns
    -------
    dict
        Counts of the checks and of their violations, with examples.

    """
    stamps = np.array([g[0] for g in goals], dtype=np.int64)
    goal_of = {g[0]: g[1] for g in goals}
    end_of = {stamp: end for _, stamp, end in paths}
    report = {'paths': len(paths), 'plans_with_status': len(plans), 'checked_goal': 0,
              'goal_mismatch': 0, 'order_violations': 0, 'older_than_newest_goal': 0,
              'examples': []}

    def bad(kind, text):
        report[kind] += 1
        if len(report['examples']) < 5:
            report['examples'].append(text)
    ordered = sorted(plans.values(), key=lambda v: int(v['plan_planning_started_ns']))
    last_goal, last_seq = -1, -1
    allowance = int(allowance_s * 1e9)
    for values in ordered:
        seq, stamp = int(values['plan_input_seq']), int(values['plan_input_stamp_ns'])
        goal_stamp = int(values['plan_goal_stamp_ns'])
        started = int(values['plan_planning_started_ns'])
        # (a) The path with this plan's stamp ends at the goal sent with its goal stamp.
        if goal_stamp in goal_of and stamp in end_of:
            report['checked_goal'] += 1
            if not np.allclose(end_of[stamp], goal_of[goal_stamp], atol=1e-6):
                bad('goal_mismatch', 'plan seq %d ends at %s, its goal was %s'
                    % (seq, end_of[stamp], goal_of[goal_stamp]))
        # (b) In planning-start order nothing older is answered.
        if goal_stamp < last_goal or seq <= last_seq:
            bad('order_violations', 'plan seq %d goal stamp %d after seq %d goal stamp %d'
                % (seq, goal_stamp, last_seq, last_goal))
        last_goal, last_seq = max(last_goal, goal_stamp), max(last_seq, seq)
        # (c) The newest goal sent allowance_s before planning start is answered (or newer).
        k = int(np.searchsorted(stamps, started - allowance, side='right')) - 1
        if k >= 0 and goal_stamp < stamps[k]:
            bad('older_than_newest_goal', 'plan seq %d answers goal stamp %d, goal %d was '
                'sent %.3f s before its start' % (seq, goal_stamp, stamps[k],
                                                  (started - stamps[k]) * 1e-9))
    report['ok'] = bool(report['checked_goal'] and not (
        report['goal_mismatch'] or report['order_violations'] or
        report['older_than_newest_goal']))
    return report


def run_soak(seconds, domain_id=141, warmup_s=None, log=print):
    """Run the soak for ``seconds``; return the figures (see the module docstring)."""
    warmup_s = warmup_s if warmup_s is not None else min(60.0, seconds / 3.0)
    ctx = Context(domain_id)
    process = NodeProcess(['--ros-args', '-p', 'setpoint_rate:=20.0'], domain_id)
    try:
        client = LoadClient(ctx)
        if not client.matched(30.0):
            raise RuntimeError('planner process not discovered:\n' + process.output())
        ps = psutil.Process(process.process.pid)
        client.start()
        started = time.monotonic()
        rss = []          # (seconds since start, MB)
        alive = True
        next_report = 60.0
        while time.monotonic() - started < seconds:
            time.sleep(1.0)
            if process.process.poll() is not None:
                alive = False
                break
            elapsed = time.monotonic() - started
            rss.append((elapsed, ps.memory_info().rss / 2 ** 20))
            if elapsed >= next_report:
                log('soak: %.0f s, RSS %.1f MB, %d paths' % (elapsed, rss[-1][1],
                                                             len(client.paths)))
                next_report += 60.0
        client.stop()
        time.sleep(1.0)  # the last plans and statuses arrive
        code, exit_s = process.stop(signal.SIGINT) if alive else (process.process.poll(), 0)
        output = process.output()
        with client.lock:
            goals, paths = list(client.goals), list(client.paths)
            plans, params = dict(client.plans), list(client.param_results)
            errors = list(client.errors)
        duration = time.monotonic() - started
        times = np.array([t for t, _ in rss])
        mem = np.array([m for _, m in rss])
        base = mem[(times >= warmup_s) & (times < warmup_s + 10.0)]
        tail = mem[times >= times[-1] - 10.0] if len(times) else mem
        goal_stamps = {g[0] for g in goals}
        # A path stamped with a goal's stamp answers that goal (its newest input).
        latency = [(received - stamp) * 1e-9 for received, stamp, _ in paths
                   if stamp in goal_stamps]
        answered = {int(v['plan_goal_stamp_ns']) for v in plans.values()} & goal_stamps
        planning_ms = [float(v['planning_ms']) for v in plans.values() if v.get('planning_ms')]
        result = {
            'seconds': round(duration, 1), 'warmup_s': warmup_s,
            'rates_hz': {'obstacles': 50, 'goals': 5, 'parameters': 1},
            'sent': {'obstacles': client.obstacles, 'goals': len(goals),
                     'parameters': len(params),
                     'parameters_accepted': int(sum(params))},
            'crashes': int(not alive or code != 0),
            'exit_code': code, 'exit_s': round(exit_s, 3),
            'traceback_in_output': 'Traceback' in output,
            'error_statuses': len(errors), 'error_examples': errors[:5],
            'rss_mb': {'start': float(mem[0]) if len(mem) else None,
                       'after_warmup': float(np.median(base)) if len(base) else None,
                       'end': float(np.median(tail)) if len(tail) else None,
                       'max': float(mem.max()) if len(mem) else None},
            'plans_published': len(paths),
            'goals_answered': len(answered),
            'staleness': check_staleness(goals, paths, plans),
            'latency_goal_to_path_s': percentiles(latency),
            'planning_ms': percentiles(planning_ms),
        }
        r = result['rss_mb']
        result['rss_growth_mb'] = None if r['end'] is None or r['after_warmup'] is None \
            else round(r['end'] - r['after_warmup'], 2)
        ctx.remove(client.node)
        return result
    finally:
        process.kill()
        ctx.close()


class Probe:
    """Watches one node process in its namespace: paths and setpoints received."""

    def __init__(self, ctx, namespace):
        self.ctx = ctx
        self.node = ctx.node('mpemda_shutdown_probe', namespace)
        self.paths = 0
        self.setpoint_at = None
        self.node.create_subscription(Path, 'planned_path', self._on_path, LATCHED)
        self.node.create_subscription(JointState, 'joint_setpoints', self._on_setpoint, 10)
        self.goal_pub = self.node.create_publisher(PoseStamped, 'goal_pose', RELIABLE_1)

    def _on_path(self, msg):
        self.paths += 1

    def _on_setpoint(self, msg):
        self.setpoint_at = time.monotonic()

    def wait(self, predicate, timeout):
        """Wait until ``predicate()`` holds; return whether it did."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.01)
        return False

    def close(self):
        """Destroy the probe node."""
        self.ctx.remove(self.node)


STATE_ARGS = {
    # AUTO over 3003 ES walks with a clearance no path can keep: with no feasible candidate
    # the early stop never fires (it needs a best J > 0), so the sweep runs ~12 s (the time
    # budget is raised so that it does not cut the sweep).
    'planning': ['-p', 'variant:=AUTO', '-p', 'n_sweep:=[1.0, 3.0, 0.002]',
                 '-p', 'clearance:=3.0', '-p', 'time_budget:=60.0'],
    'streaming': ['-p', 'setpoint_rate:=50.0'],
    'idle': ['-p', 'stream_setpoints:=false', '-p', 'execution.auto_start:=false'],
}


#: The node's log line of a finished plan ('plan SUCCEEDED: ...', 'plan NO_PATH: ...').
_PLAN_OUTCOME = re.compile(r'plan [A-Z_]+: ')


def shutdown_once(ctx, index, state, signum, domain_id, timeout=30.0):
    """Start a node, bring it to ``state``, send ``signum``; return the run's record."""
    namespace = '/shutdown_%d_%d' % (os.getpid(), index)
    probe = Probe(ctx, namespace)
    process = NodeProcess(['--ros-args', '-r', '__ns:=' + namespace] + STATE_ARGS[state],
                          domain_id)
    record = {'index': index, 'state': state, 'signal': signal.Signals(signum).name}
    try:
        if state == 'planning':
            # The worker starts planning in the node's constructor: once its subscription
            # is discovered the AUTO sweep (thousands of walks) is running.
            reached = probe.wait(lambda: probe.goal_pub.get_subscription_count() > 0, timeout)
            time.sleep(0.1)
        elif state == 'streaming':
            reached = probe.wait(lambda: probe.setpoint_at is not None, timeout)
        else:
            reached = probe.wait(lambda: probe.paths > 0, timeout)
            time.sleep(0.2)
        code, seconds = process.stop(signum)
        output = process.output()
        if state == 'planning':
            # Still planning at the signal: no outcome of the plan was logged.
            reached = reached and _PLAN_OUTCOME.search(output) is None
        elif state == 'streaming':
            reached = reached and time.monotonic() - probe.setpoint_at < 1.0 + seconds
        record.update(state_reached=bool(reached), exit_code=code, seconds=round(seconds, 3),
                      traceback='Traceback' in output,
                      ok=bool(reached and code == 0 and seconds < 1.0 and
                              'Traceback' not in output))
        if not record['ok']:
            record['output_tail'] = output[-2000:]
        return record
    finally:
        process.kill()
        probe.close()


def run_shutdown(count, domain_id=142, log=print):
    """Stop ``count`` node processes by SIGINT/SIGTERM in the three states; return figures."""
    ctx = Context(domain_id)
    states = ('planning', 'streaming', 'idle')
    signals = (signal.SIGINT, signal.SIGTERM)
    runs = []
    try:
        for i in range(count):
            state, signum = states[i % 3], signals[(i // 3) % 2]
            runs.append(shutdown_once(ctx, i, state, signum, domain_id))
            if not runs[-1]['ok']:
                log('shutdown run %d (%s, %s) FAILED: %s' % (i, state, runs[-1]['signal'],
                                                             runs[-1]))
    finally:
        ctx.close()
    seconds = [r['seconds'] for r in runs]
    summary = {'runs': len(runs), 'ok': sum(r['ok'] for r in runs),
               'exit_code_0': sum(r['exit_code'] == 0 for r in runs),
               'within_1s': sum(r['seconds'] < 1.0 for r in runs),
               'tracebacks': sum(r['traceback'] for r in runs),
               'state_reached': sum(r['state_reached'] for r in runs),
               'exit_s': percentiles(seconds), 'by_state': {}}
    for state in states:
        for sig in ('SIGINT', 'SIGTERM'):
            sel = [r for r in runs if r['state'] == state and r['signal'] == sig]
            summary['by_state']['%s/%s' % (state, sig)] = {
                'runs': len(sel), 'ok': sum(r['ok'] for r in sel),
                'max_exit_s': max((r['seconds'] for r in sel), default=None)}
    summary['failures'] = [r for r in runs if not r['ok']]
    return summary


def main(argv=None):
    """Run the soak (``--minutes``) or the shutdown series (``--shutdown N``)."""
    parser = argparse.ArgumentParser(description=__doc__.strip().split('\n')[0])
    parser.add_argument('--minutes', type=float, default=None, help='soak duration')
    parser.add_argument('--shutdown', type=int, default=None, help='number of stop runs')
    parser.add_argument('--domain', type=int, default=None, help='ROS_DOMAIN_ID')
    parser.add_argument('--output', default=None, help='JSON file (default bench/results)')
    parser.add_argument('--warmup', type=float, default=None,
                        help='soak warm-up before the RSS baseline (s; default a third, <= 60)')
    parser.add_argument('--executable', default=None,
                        help="the planner executable (default: this environment's planner)")
    args = parser.parse_args(argv)
    EXECUTABLE[0] = args.executable
    if args.output is None:
        os.makedirs(RESULTS, exist_ok=True)
    if args.shutdown:
        result = run_shutdown(args.shutdown, args.domain or 142)
        output = args.output or os.path.join(RESULTS, 'shutdown.json')
        passed = result['ok'] == result['runs']
    else:
        minutes = 10.0 if args.minutes is None else args.minutes
        result = run_soak(minutes * 60.0, args.domain or 141, warmup_s=args.warmup)
        output = args.output or os.path.join(RESULTS, 'soak.json')
        passed = (result['crashes'] == 0 and result['staleness']['ok'] and
                  not result['traceback_in_output'] and result['rss_growth_mb'] is not None
                  and result['rss_growth_mb'] < 20.0)
    with open(output, 'w') as fh:
        json.dump(result, fh, indent=2)
        fh.write('\n')
    print(json.dumps({k: v for k, v in result.items() if k != 'failures'}, indent=2))
    print('written to %s: %s' % (output, 'PASS' if passed else 'FAIL'))
    return 0 if passed else 1


if __name__ == '__main__':
    sys.exit(main())
