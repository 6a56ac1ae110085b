"""
The planner node as a user runs it: its console script in a separate process.

A client in this process talks to it over DDS only (topics, services, parameter services),
then stops it with SIGINT or SIGTERM and checks a clean exit within one second.
"""

import os
import signal
import subprocess
import tempfile
import threading
import time

from diagnostic_msgs.msg import DiagnosticStatus
from mpemda_ros import conversions as conv
from mpemda_ros import scene as scene_mod
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from ros_helpers import (check_plan, Client, NO_EXECUTABLE, paper_scene, path_of,
                         planner_executable, point_at_x, sphere_marker)
from visualization_msgs.msg import Marker, MarkerArray

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STARTUP_TIMEOUT = 20.0
TIMEOUT = 10.0


class PlannerProcess:
    """The node started through its console script, with its output collected."""

    def __init__(self, *args):
        executable = planner_executable()
        if executable is None:
            pytest.skip(NO_EXECUTABLE)
        # Outside the source tree, so that the installed package runs, as for a user.
        self.process = subprocess.Popen([executable] + list(args), cwd=tempfile.gettempdir(),
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True)
        self.stdout = self.stderr = ''

    def stop(self, signum):
        """Send ``signum``; return (exit code, seconds to exit)."""
        started = time.monotonic()
        self.process.send_signal(signum)
        try:
            self.stdout, self.stderr = self.process.communicate(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.stdout, self.stderr = self.process.communicate()
            return None, time.monotonic() - started
        return self.process.returncode, time.monotonic() - started

    def kill(self):
        """Kill the process if it still runs (test cleanup)."""
        if self.process.poll() is None:
            self.process.kill()
            self.stdout, self.stderr = self.process.communicate()


@pytest.fixture(scope='module')
def client():
    """Yield a client node spinning in a background thread of a private context."""
    context = rclpy.Context()
    rclpy.init(context=context)
    c = Client(context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(c.node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield c
    executor.shutdown(timeout_sec=1.0)
    c.node.destroy_node()
    rclpy.try_shutdown(context=context)
    thread.join(2.0)


def _startup(client, process):
    after = client.count('path')
    msg = client.wait('path', after, timeout=STARTUP_TIMEOUT)
    if msg is None:
        process.kill()
        pytest.fail('no startup plan from the node process; stderr:\n' + process.stderr)
    # Discovery of the new process's endpoints by the module's client: as long as the
    # startup plan may take (a loaded CI machine took over 10 s twice).
    if not client.wait_matched(timeout=STARTUP_TIMEOUT):
        seen = {'goal_pose': client.goal_pub.get_subscription_count(),
                'obstacles': client.obstacles_pub.get_subscription_count(),
                'obstacle_cloud': client.cloud_pub.get_subscription_count(),
                'set_parameters': client.set_client.service_is_ready(),
                '~/replan': client.replan_client.service_is_ready()}
        process.kill()
        pytest.fail('planner services and subscriptions not discovered: %s; stderr:\n%s'
                    % (seen, process.stderr))
    return msg


def test_process_with_params_file_full_interface_then_sigint(client):
    process = PlannerProcess('--ros-args', '--params-file',
                             os.path.join(ROOT, 'config', 'planner.yaml'))
    try:
        scene = paper_scene()
        start_path = path_of(_startup(client, process))
        check_plan(start_path, [20, 0, 0], scene)

        # A goal as RViz's goal tool publishes it.
        after = client.count('path')
        sent = time.monotonic()
        client.publish_goal([19.0, 0.0, 0.0])
        msg = client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], [19, 0, 0]))
        latency = time.monotonic() - sent
        assert msg is not None, 'no path to the published goal'
        check_plan(path_of(msg), [19, 0, 0], scene)
        print('goal -> planned_path latency %.3f s' % latency)

        # Trajectory: 1 + 2N joints, time = feed / feed_speed (0.5 m/s in planner.yaml).
        traj = client.wait('trajectory', 0, lambda m: len(m.points) and np.isclose(
            m.points[-1].positions[0] - m.points[0].positions[0],
            0.5 * (m.points[-1].time_from_start.sec +
                   1e-9 * m.points[-1].time_from_start.nanosec)))
        assert traj is not None and len(traj.joint_names) == 17
        t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec
                      for p in traj.points])
        assert np.all(np.diff(t) >= 0)

        # Streaming setpoints and cable commands.
        setpoint = client.wait('setpoints', client.count('setpoints'))
        assert setpoint is not None and len(setpoint.name) == len(setpoint.position) == 17
        cables = client.wait('cables', client.count('cables'))
        assert cables is not None and len(cables.data) == 8 * 3
        assert [d.label for d in cables.layout.dim] == ['link', 'cable']

        # Back to the default goal through the goal parameter, then an obstacle on the path.
        after = client.count('path')
        assert client.set_parameters(goal=[20.0, 0.0, 0.0])[0].successful
        msg = client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], [20, 0, 0]))
        assert msg is not None
        # AUTO finds a way around the sphere wherever it sits (one variant may not).
        after = client.count('path')
        assert client.set_parameters(variant='AUTO')[0].successful
        msg = client.wait('path', after, timeout=3 * TIMEOUT)
        assert msg is not None
        mid = point_at_x(path_of(msg), 10.0)
        after = client.count('path')
        client.obstacles_pub.publish(MarkerArray(markers=[sphere_marker(1, mid, 0.4)]))
        msg = client.wait('path', after)
        assert msg is not None, 'no replan around the obstacle marker'
        sphere = scene_mod.Sphere(radius=0.4, pose=scene_mod.Pose.from_xyz_rpy(mid, [0, 0, 0]),
                                  name='m')
        scene = scene.replace(obstacles=scene.obstacles + (sphere,))
        check_plan(path_of(msg), [20, 0, 0], scene)

        # A best-effort cloud on the new path: the path violates it, so the node replans.
        centre = point_at_x(path_of(msg), 18.0)
        points = centre + np.random.default_rng(4).normal(scale=0.1, size=(300, 3))
        after, diag = client.count('path'), client.count('diagnostics')
        client.cloud_pub.publish(conv.xyz_to_pointcloud2(points, 'world'))
        cloud_path = client.wait('path', after)
        if cloud_path is not None:
            cloud = scene_mod.PointCloud(points=points, inflation=0.1, name='c')
            check_plan(path_of(cloud_path), [20, 0, 0],
                       scene.replace(obstacles=scene.obstacles + (cloud,)))
        else:  # the planner found no path around it: reported, the old plan kept
            assert client.wait('diagnostics', diag, lambda m: m.status[0].level ==
                               DiagnosticStatus.ERROR) is not None

        # Parameters: a valid change, and refused ones that leave the value unchanged.
        assert client.set_parameters(n=1.2)[0].successful
        assert client.get_parameter('n') == 1.2
        for values, name in (({'variant': 'XYZ'}, 'variant'),
                             ({'psi_max_deg': 45.0}, 'psi_max_deg'),
                             ({'replan_policy': 'never'}, 'replan_policy')):
            before = client.get_parameter(name)
            result = client.set_parameters(**values)[0]
            assert not result.successful and result.reason
            assert client.get_parameter(name) == before

        # Diagnostics report the last plan.
        status = client.wait_diagnostic(0, 'SUCCEEDED')
        assert status is not None and status.level == DiagnosticStatus.OK
        values = {kv.key: kv.value for kv in status.values}
        assert {'status', 'variant', 'n', 'P_long', 'max_psi_deg', 'min_d_obs', 'J',
                'planning_ms'} <= set(values)

        code, seconds = process.stop(signal.SIGINT)
    finally:
        # The latched obstacles would reach the next node: leave an empty set behind.
        client.obstacles_pub.publish(MarkerArray(markers=[Marker(action=Marker.DELETEALL)]))
        process.kill()
    print('SIGINT: exit code %s after %.3f s' % (code, seconds))
    assert code == 0, process.stderr
    assert seconds < 1.0
    assert 'Traceback' not in process.stderr, process.stderr
    assert 'plan SUCCEEDED: variant ES3' in process.stderr
    # The reason for replanning is logged after the new path is out, but before its summary.
    lines = process.stderr.splitlines()
    replans = [i for i, line in enumerate(lines) if 'replanning: new obstacles' in line]
    assert replans, process.stderr
    assert any('plan SUCCEEDED' in line for line in lines[replans[0] + 1:]), process.stderr


def test_process_no_arguments_one_summary_then_sigterm(client):
    process = PlannerProcess()
    try:
        path = path_of(_startup(client, process))
        check_plan(path, [20, 0, 0], paper_scene())
        time.sleep(0.3)
        code, seconds = process.stop(signal.SIGTERM)
    finally:
        process.kill()
    print('SIGTERM: exit code %s after %.3f s' % (code, seconds))
    assert code == 0, process.stderr
    assert seconds < 1.0
    assert 'Traceback' not in process.stderr, process.stderr
    summaries = [line for line in process.stderr.splitlines() if 'plan SUCCEEDED' in line]
    assert len(summaries) == 1, process.stderr
    for field in ('variant ES3', 'n 1.5', 'P_long', 'max psi', 'min d_obs', 'J x 100', 'ms'):
        assert field in summaries[0]


def test_process_bad_params_file_value_exits_cleanly(tmp_path):
    params = tmp_path / 'bad.yaml'
    params.write_text('mpemda_planner:\n  ros__parameters:\n    psi_max_deg: 50.0\n')
    process = PlannerProcess('--ros-args', '--params-file', str(params))
    try:
        process.stdout, process.stderr = process.process.communicate(timeout=TIMEOUT)
    finally:
        process.kill()
    assert process.process.returncode == 1
    assert 'psi_max_deg' in process.stderr and 'Traceback' not in process.stderr


def test_process_sigint_while_planning_exits_within_a_second(client):
    # AUTO sweeps the whole n grid: the stop must cancel it, not wait for it.
    # 3 x 1001 ES walks: planning lasts seconds however fast the planner gets (the time
    # budget is raised so that it does not end the sweep first).
    sweep = [1.0, 3.0, 0.002]
    # The arm stays at its initial pose: on a moving arm the 60 s budget's stopping
    # distance would keep the whole path, and the replan would have nothing to sweep.
    process = PlannerProcess('--ros-args', '-p', 'execution.auto_start:=false')
    try:
        # The startup plan (the default, fast ES3) first; then the sweep, which the signal
        # must cancel, starts when the parameters ask for it, however long discovery took.
        _startup(client, process)
        paths = client.count('path')
        assert all(r.successful for r in client.set_parameters(
            variant='AUTO', time_budget=60.0, n_sweep=sweep))
        assert np.allclose(list(client.get_parameter('n_sweep')), sweep)
        time.sleep(0.2)
        code, seconds = process.stop(signal.SIGINT)
    finally:
        process.kill()
    print('SIGINT while planning: exit code %s after %.3f s' % (code, seconds))
    summaries = [line for line in process.stderr.splitlines() if 'plan SUCCEEDED' in line]
    assert len(summaries) == 1, 'the replanned sweep ended before the signal'
    assert client.count('path') == paths
    assert code == 0, process.stderr
    assert seconds < 1.0
    assert 'Traceback' not in process.stderr, process.stderr
