"""
Reliability of the planner node: invariant, faults, shutdown, short soak.

* The invariant (mpemda_ros/invariants.py) recomputes clearance and deflection of what
  will be published independently of the planner; a result with falsified metrics is
  caught, reported (diagnostics ERROR, log) and never published.
* Faults: a planner exception in the worker, a scene file that disappears or becomes
  invalid, a cloud publisher that stops.
* Shutdown: SIGINT/SIGTERM while planning, streaming or idle (12 runs here; 100 by
  ``python bench/soak.py --shutdown 100``).
* A 30 s soak with the checks of ``python bench/soak.py --minutes 10``.
"""

import dataclasses
import json
import os
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticStatus
from mpemda_ros import conversions as conv, follow, invariants, pipeline
from mpemda_ros import resources, scene as scene_mod
from mpemda_ros.node import core, planning
from mpemda_ros.problem import PlannerConfig, PlanningProblem, PlanStatus
import numpy as np
import pytest
from ros_helpers import (extra_domain, NO_EXECUTABLE, paper_scene, path_of, planner_executable,
                         planner_in_process, point_at_x, ROOT, sphere_marker, status_values,
                         wait_idle, wait_status, wait_until)
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray
import yaml

# The in-process planner (on the session's domain) lives until the end of the module: the
# node processes of the shutdown runs and of the soak run on domains of their own.
SHUTDOWN_DOMAIN_ID = extra_domain(1)
SOAK_DOMAIN_ID = extra_domain(2)


# ------------------------------------------------------------------ invariant (pure)
@pytest.fixture(scope='module')
def honest():
    """Return (problem, result, motion) of a real ES3 plan of the paper scene."""
    scene = paper_scene()
    problem = PlanningProblem(scene=scene, start=np.zeros(3), goal=np.array([20.0, 0, 0]),
                              straight_length=7.0, config=PlannerConfig())
    result = pipeline.plan(problem)
    assert result.status is PlanStatus.SUCCEEDED
    motion = follow.compute_motion(result.path, follow.ArmModel(), 7.0,
                                   feed_step=planning.FEED_STEP)
    return problem, result, motion


def test_invariant_accepts_an_honest_plan(honest):
    problem, result, motion = honest
    assert invariants.check_plan(problem, result, motion) == []


def test_invariant_recomputes_psi_from_published_values(honest):
    _, result, motion = honest
    from_joints = invariants.psi_from_joints(motion.joints)
    from_angles = invariants.psi_from_angles(motion.positions)
    assert np.allclose(from_joints, np.degrees(motion.psi), atol=1e-6)
    assert np.allclose(from_angles, from_joints, atol=1e-6)
    scene = paper_scene()
    assert invariants.dense_min_distance(scene, result.path) >= result.metrics.min_d_obs
    assert scene.distance(result.path).min() >= result.metrics.min_d_obs


def test_invariant_catches_falsified_claims(honest):
    problem, result, motion = honest
    metrics = result.metrics
    # A claimed deflection below the real one.
    lie = dataclasses.replace(result, metrics=dataclasses.replace(metrics, max_psi_deg=20.0))
    assert any('claimed 20.000' in v for v in invariants.check_plan(problem, lie, motion))
    # A claimed clearance above the real one.
    lie = dataclasses.replace(result, metrics=dataclasses.replace(metrics, min_d_obs=1.5))
    assert any('claimed min d_obs' in v for v in invariants.check_plan(problem, lie, motion))
    # The real path in a scene with an obstacle on it: clearance violated.
    mid = point_at_x(result.path, 12.0)
    blocker = sphere_obstacle(mid, 0.3)
    crowded = dataclasses.replace(problem, scene=problem.scene.replace(
        obstacles=problem.scene.obstacles + (blocker,)))
    found = invariants.check_plan(crowded, result, motion)
    assert any('path clearance (lower bound)' in v for v in found)
    assert any('sampled path clearance' in v for v in found)
    # A deflection limit the motion does not keep.
    strict = dataclasses.replace(problem, config=problem.config.replace(psi_limit_deg=30.0))
    assert any('>= limit 30.000' in v for v in invariants.check_plan(strict, result, motion))
    # A motion that does not belong to the path (the tip misses the goal).
    other = dataclasses.replace(problem, goal=np.array([19.0, 0.0, 0.0]))
    found = invariants.check_plan(other, result, motion)
    assert any('not at the goal' in v for v in found)
    assert any('tip' in v for v in found)
    assert invariants.check_plan(problem, result, None) == [
        'no follow-the-leader motion for the path']


def sphere_obstacle(xyz, radius):
    """Return a scene Sphere at ``xyz``."""
    return scene_mod.Sphere(radius=radius, pose=scene_mod.Pose.from_xyz_rpy(xyz, [0, 0, 0]),
                            name='blocker')


# ------------------------------------------------------------------ node in process
@pytest.fixture(scope='module')
def ros():
    """Yield (planner, client) on the session's domain, cloud.timeout 0.5 s."""
    with planner_in_process(None, {'cloud.timeout': 0.5}) as pair:
        yield pair


def _replan(client):
    response = client.call(client.replan_client, Trigger.Request())
    assert response.success


def test_invariant_violation_in_node_is_reported_not_published(ros, monkeypatch):
    planner, client = ros
    real_plan = pipeline.plan
    blocked = {}

    def falsified(problem, cancel=None):
        # A real plan whose path is bent through an obstacle while its metrics still
        # claim the clearance of the real path.
        result = real_plan(problem, cancel)
        path = result.path.copy()
        k = int(np.searchsorted(path[:, 0], 10.0))
        path[k] = [10.0, -2.0, -1.0]        # the centre of Obs1 (sphere, radius 1.5)
        blocked['claimed'] = result.metrics.min_d_obs
        return dataclasses.replace(result, path=path)
    assert wait_idle(planner)
    before = path_of(client.latest('path'))
    paths, diag = client.count('path'), client.count('diagnostics')
    monkeypatch.setattr(core, 'plan', falsified)
    _replan(client)
    status = wait_status(client, diag, lambda s: 'INVARIANT_VIOLATED' in s.message)
    assert status is not None, 'the falsified result was not reported'
    assert status.level == DiagnosticStatus.ERROR
    assert 'path clearance' in status.message and 'claimed min d_obs' in status.message
    assert wait_idle(planner)
    time.sleep(0.2)
    assert client.count('path') == paths, 'a plan breaking its claims was published'
    assert np.allclose(path_of(client.latest('path')), before)
    # The next (honest) request is published again.
    monkeypatch.setattr(core, 'plan', real_plan)
    diag = client.count('diagnostics')
    _replan(client)
    assert client.wait('path', paths) is not None
    assert wait_status(client, diag, lambda s: s.message == 'SUCCEEDED') is not None


def test_planner_exception_is_caught_reported_and_next_request_served(ros, monkeypatch):
    planner, client = ros
    real_plan = pipeline.plan
    calls = []

    def raises_once(problem, cancel=None):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError('injected planner fault')
        return real_plan(problem, cancel)
    assert wait_idle(planner)
    monkeypatch.setattr(core, 'plan', raises_once)
    paths, diag = client.count('path'), client.count('diagnostics')
    _replan(client)
    status = wait_status(client, diag, lambda s: 'injected planner fault' in s.message)
    assert status is not None and status.level == DiagnosticStatus.ERROR
    assert status.message.startswith('internal error: RuntimeError')
    assert status_values(status)['plan_published'] == 'True'
    assert planner.worker_alive()
    # The next request is planned and published by the same worker.
    client.publish_goal([19.0, 0.5, 0.5])
    msg = client.wait('path', paths, lambda m: np.allclose(path_of(m)[-1], [19.0, 0.5, 0.5]))
    assert msg is not None, 'no plan after the planner exception'
    assert len(calls) >= 2
    assert client.set_parameters(goal=[20.0, 0.0, 0.0])[0].successful
    assert client.wait('path', paths, lambda m: np.allclose(path_of(m)[-1], [20, 0, 0]))


def _obstacles_of_next_plan(planner, client, diag, action):
    """Run ``action``; return (obstacles drawn by the plan it gives, that plan's status)."""
    seq = planner.store.version
    action()
    status = wait_status(client, diag, lambda s: s.message == 'SUCCEEDED' and
                         int(status_values(s).get('plan_input_seq') or 0) > seq)
    assert status is not None, 'no plan after the action'
    time.sleep(0.2)  # the markers published just before the status arrive
    return sum(m.ns == 'obstacles' for m in client.latest('markers').markers), status


def test_scene_file_missing_or_invalid_keeps_last_good_scene(ros, tmp_path):
    planner, client = ros
    good = yaml.safe_load(open(resources.default_scene_path()))
    four = dict(good, obstacles=good['obstacles'][:4])
    scene_file = tmp_path / 'scene.yaml'
    scene_file.write_text(yaml.safe_dump(four))
    assert wait_idle(planner)
    try:
        diag = client.count('diagnostics')
        count, _ = _obstacles_of_next_plan(planner, client, diag, lambda: client.set_parameters(
            scene_file=str(scene_file)))
        assert count == 4
        # A parameter change to a missing or an invalid file is refused.
        missing = client.set_parameters(scene_file=str(tmp_path / 'missing.yaml'))[0]
        assert not missing.successful and 'cannot read' in missing.reason
        bad = tmp_path / 'bad.yaml'
        negative = dict(good, obstacles=[dict(good['obstacles'][0], radius=-1.0)])
        bad.write_text(yaml.safe_dump(negative))
        invalid = client.set_parameters(scene_file=str(bad))[0]
        assert not invalid.successful and 'radius' in invalid.reason
        assert client.get_parameter('scene_file') == str(scene_file)
        # The file becomes invalid: re-setting the parameter is refused, the scene stays.
        scene_file.write_text('start: [0, 0\n')
        refused = client.set_parameters(scene_file=str(scene_file))[0]
        assert not refused.successful and 'invalid YAML' in refused.reason
        # ~/replan reloads the file: invalid -> WARN, planned with the last good scene.
        diag = client.count('diagnostics')
        count, ok = _obstacles_of_next_plan(planner, client, diag, lambda: _replan(client))
        status = wait_status(client, diag, lambda s: 'cannot reload scene_file' in s.message)
        assert status is not None and status.level == DiagnosticStatus.WARN
        assert count == 4 and 'invalid YAML' in status_values(ok)['scene_warning']
        # The file disappears: the same.
        os.remove(scene_file)
        diag = client.count('diagnostics')
        count, ok = _obstacles_of_next_plan(planner, client, diag, lambda: _replan(client))
        status = wait_status(client, diag, lambda s: 'cannot reload scene_file' in s.message
                             and 'cannot read' in s.message)
        assert status is not None and status.level == DiagnosticStatus.WARN
        assert count == 4 and 'cannot read' in status_values(ok)['scene_warning']
        # A valid file again: ~/replan loads it (so the reload really happens).
        scene_file.write_text(yaml.safe_dump(good))
        diag = client.count('diagnostics')
        count, ok = _obstacles_of_next_plan(planner, client, diag, lambda: _replan(client))
        assert count == 5 and 'scene_warning' not in status_values(ok)
    finally:
        assert client.set_parameters(scene_file='')[0].successful
        assert wait_idle(planner)


def test_stopped_cloud_publisher_gives_stale_warning_and_keeps_cloud(ros):
    planner, client = ros
    assert client.get_parameter('cloud.timeout') == 0.5
    refused = client.set_parameters(cloud__timeout=-1.0)[0]
    assert not refused.successful and 'cloud.timeout' in refused.reason
    points = np.array([[3.0, 4.0, 3.0], [3.1, 4.0, 3.0], [3.0, 4.1, 3.0]])  # off the path
    diag = client.count('diagnostics')
    sent = time.monotonic()
    for _ in range(3):  # a publisher at 10 Hz, then it stops
        client.cloud_pub.publish(conv.xyz_to_pointcloud2(points, 'world'))
        time.sleep(0.1)
    assert wait_until(lambda: planner.store.cloud is not None)
    status = wait_status(client, diag, lambda s: s.message.startswith('cloud stale'))
    waited = time.monotonic() - sent
    assert status is not None, 'no cloud stale warning'
    assert status.level == DiagnosticStatus.WARN and waited >= 0.5
    assert status_values(status)['cloud_stale'] == 'True'
    assert 'the last cloud is kept' in status.message
    # The cloud is kept: a replan still draws it (POINTS marker of the cloud obstacle).
    after = client.count('markers')
    _replan(client)
    msg = client.wait('markers', after)
    assert msg is not None and any(m.type == Marker.POINTS for m in msg.markers)
    # The publisher resumes: no longer stale.
    diag = client.count('diagnostics')
    client.cloud_pub.publish(conv.xyz_to_pointcloud2(points, 'world'))
    status = wait_status(client, diag, lambda s: 'still valid' in s.message)
    assert status is not None and status_values(status)['cloud_stale'] == 'False'
    # cloud.timeout 0 disables the watchdog.
    assert client.set_parameters(cloud__timeout=0.0)[0].successful
    diag = client.count('diagnostics')
    time.sleep(1.0)
    assert wait_status(client, diag, lambda s: 'cloud stale' in s.message, timeout=0.1) is None
    assert client.set_parameters(cloud__timeout=0.5)[0].successful


def test_obstacle_stream_does_not_starve_goals(ros):
    # Obstacle updates at 100 Hz must not preempt the plans for new goals (they are
    # checked against the newest obstacles instead); a blocker on the path replans.
    planner, client = ros
    assert wait_idle(planner)
    paths = client.count('path')
    goal = [19.5, 0.5, 0.0]
    client.publish_goal(goal)
    deadline = time.monotonic() + 3.0
    i = 0
    got = None
    while time.monotonic() < deadline and got is None:
        i += 1
        client.obstacles_pub.publish(soak_marker(i))
        time.sleep(0.01)
        msg = client.latest('path')
        if client.count('path') > paths and np.allclose(path_of(msg)[-1], goal):
            got = msg
    assert got is not None, 'obstacle updates starved the goal'
    mid = point_at_x(path_of(got), 12.0)
    # Let the node finish the updates of the stream (their "still valid" statuses must not
    # be taken for the answer to the blocker below).
    assert wait_idle(planner)
    time.sleep(0.3)
    assert wait_idle(planner)
    paths, diag = client.count('path'), client.count('diagnostics')
    blocker = sphere_marker(99, mid, 0.3)
    client.obstacles_pub.publish(soak_marker(i + 1, extra=blocker))
    # The node replans: a new path that clears the blocker, or (when the planner finds
    # none) an ERROR status; never a silent "still valid". (A "still valid" status after
    # ``diag`` may be the 1 Hz repeat of the stream's last one, so the test asks for the
    # replan's outcome instead of the absence of that message.)
    assert wait_until(lambda: client.count('path') > paths or wait_status(
        client, diag, lambda s: s.level == DiagnosticStatus.ERROR, timeout=0.05) is not None)
    if client.count('path') > paths:
        scene = paper_scene()
        extra = (sphere_obstacle(mid, 0.3), sphere_obstacle(soak_xyz(i + 1), 0.3))
        scene = scene.replace(obstacles=scene.obstacles + extra)
        assert invariants.dense_min_distance(scene, path_of(client.latest('path'))) > 0.6
    client.obstacles_pub.publish(soak_marker(0, delete_all=True))
    assert client.set_parameters(goal=[20.0, 0.0, 0.0])[0].successful
    assert wait_idle(planner)


def soak_xyz(i):
    """Return the position of the moving test sphere at step ``i`` (beside the path)."""
    return [4.0 + 0.5 * np.cos(0.02 * i), 4.5 + 0.5 * np.sin(0.02 * i), 3.0]


def soak_marker(i, extra=None, delete_all=False):
    """Return a MarkerArray: DELETEALL, the moving sphere and optionally one more marker."""
    markers = [Marker(action=Marker.DELETEALL)]
    if not delete_all:
        markers.append(sphere_marker(1, soak_xyz(i), 0.3, ns='soak'))
        if extra is not None:
            markers.append(extra)
    return MarkerArray(markers=markers)


# ------------------------------------------------------------------ processes
def _require_console_script():
    if planner_executable() is None:
        pytest.skip(NO_EXECUTABLE)


def run_soak_script(tmp_path, *args):
    """
    Run ``bench/soak.py`` as a user runs it, on the planner every process test starts.

    The planner is found as ros2 run finds it (the ament index first), also under colcon
    test; the script's JSON result is returned.
    """
    output = os.path.join(str(tmp_path), 'soak.json')
    command = [sys.executable, os.path.join(ROOT, 'bench', 'soak.py'), '--output', output,
               '--executable', planner_executable()] + list(args)
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert os.path.exists(output), done.stdout + done.stderr
    with open(output) as handle:
        return json.load(handle), done


def test_signal_ends_process_within_a_second(tmp_path):
    """SIGINT and SIGTERM while planning, streaming and idle, twice each: exit 0 within 1 s."""
    _require_console_script()
    result, done = run_soak_script(tmp_path, '--shutdown', '12', '--domain',
                                   str(SHUTDOWN_DOMAIN_ID))
    print(json.dumps(result['by_state'], indent=1))
    assert result['runs'] == 12, done.stdout + done.stderr
    for state in ('planning', 'streaming', 'idle'):
        for signame in ('SIGINT', 'SIGTERM'):
            assert result['by_state']['%s/%s' % (state, signame)]['runs'] == 2
    assert result['state_reached'] == 12, result['failures']
    assert result['exit_code_0'] == 12, result['failures']
    assert result['within_1s'] == 12, result['failures']
    assert result['tracebacks'] == 0, result['failures']
    assert done.returncode == 0, done.stdout + done.stderr


def test_short_soak(tmp_path):
    """
    30 s of the soak: obstacles 50 Hz, goals 5 Hz, parameters 1 Hz, the same checks.

    RSS: warm-up 10 s, then the median of the last 10 s against that of the 10 s after
    warm-up; the bound is the soak's 20 MB (the 10-minute run measures about 0 MB, so the
    short run needs no looser bound).
    """
    _require_console_script()
    result, _ = run_soak_script(tmp_path, '--minutes', '0.5', '--warmup', '10', '--domain',
                                str(SOAK_DOMAIN_ID))
    print('short soak: %s' % {k: result[k] for k in (
        'plans_published', 'goals_answered', 'rss_growth_mb', 'latency_goal_to_path_s')})
    assert result['crashes'] == 0 and result['exit_code'] == 0, result
    assert not result['traceback_in_output'], result
    assert result['error_statuses'] == 0, result['error_examples']
    assert result['sent']['obstacles'] > 30 * 50 * 0.5 and result['sent']['goals'] > 30 * 5 * 0.5
    assert result['sent']['parameters_accepted'] >= 20
    staleness = result['staleness']
    assert staleness['ok'], staleness
    assert staleness['checked_goal'] >= 20
    assert result['goals_answered'] >= 10, result
    assert result['rss_growth_mb'] < 20.0, result['rss_mb']
    assert result['latency_goal_to_path_s']['p95'] < 5.0, result['latency_goal_to_path_s']
