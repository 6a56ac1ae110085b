"""
The node in a robot stack, over real DDS: namespaces, QoS, parameters, ~/plan, --help.

Each test starts its planners in a private context of the session's ROS domain and talks to
them only through topics and services, as other nodes of a stack would.
"""

import os
import subprocess
import sys
import threading
import time

from geometry_msgs.msg import PoseStamped
from mpemda_ros import conversions as conv
from mpemda_ros import node as node_mod
from mpemda_ros.node import core, parameters, planning, shell
from mpemda_ros.problem import PlanResult, PlanStatus
from nav_msgs.srv import GetPlan
import numpy as np
import pytest
from rcl_interfaces.srv import GetParameters, ListParameters
import rclpy
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from ros_helpers import (check_plan, Client, paper_scene, path_of, planner_in_process, ROOT,
                         ros_context, sphere_marker, spinning, status_values, TIMEOUT,
                         wait_idle, wait_status, wait_until)
from std_msgs.msg import Header
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray
import yaml

GOAL = [19.0, 0.5, 0.5]          # reachable in the paper scene (test_node_inprocess)
INSIDE_OBS1 = [10.0, -2.0, -1.0]   # the centre of the paper scene's first obstacle (Obs1)


def pose(xyz, frame='world'):
    """Return a PoseStamped at ``xyz`` with the identity orientation."""
    msg = PoseStamped(header=Header(frame_id=frame))
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in xyz)
    msg.pose.orientation.w = 1.0
    return msg


# ---------------------------------------------------------------- namespaces, two arms
def test_two_namespaced_planners_answer_only_their_own_topics():
    with ros_context() as context:
        planners = [node_mod.PlannerNode(context=context, namespace=ns)
                    for ns in ('/arm1', '/arm2')]
        clients = [Client(context, ns) for ns in ('/arm1', '/arm2')]
        nodes = planners + [c.node for c in clients]
        with spinning(context, nodes, MultiThreadedExecutor):
            for client in clients:
                assert client.wait_matched() and client.wait('path') is not None
            for planner in planners:
                assert wait_idle(planner)
            arm1, arm2 = clients
            assert (arm1.status_prefix, arm2.status_prefix) == ('arm1/mpemda_planner:',
                                                                'arm2/mpemda_planner:')
            before2, plan2 = arm2.count('path'), planners[1].store.plan
            after1, diag = arm1.count('path'), arm1.count('diagnostics')
            arm1.publish_goal(GOAL)
            msg = arm1.wait('path', after1, lambda m: np.allclose(path_of(m)[-1], GOAL))
            assert msg is not None, '/arm1/goal_pose did not move /arm1/planned_path'
            check_plan(path_of(msg), GOAL, paper_scene())
            status = wait_status(arm1, diag, lambda s: s.message == 'SUCCEEDED')
            assert status.name == 'arm1/mpemda_planner: plan'
            assert wait_idle(planners[1])
            time.sleep(0.3)   # time for a wrong delivery to arrive, if there were one
            assert arm2.count('path') == before2 and planners[1].store.plan is plan2
            assert np.allclose(path_of(arm2.latest('path'))[-1], [20.0, 0.0, 0.0])
            # Both see all of /diagnostics; the status names tell the arms apart, and only
            # arm1's answers the new goal.
            names = {s.name for _, m in arm2.received['diagnostics'] for s in m.status}
            assert {'arm1/mpemda_planner: plan', 'arm2/mpemda_planner: plan'} <= names
            latest2 = [s for _, m in arm1.received['diagnostics'] for s in m.status
                       if s.name.startswith('arm2/')][-1]
            assert status_values(latest2)['plan_input_seq'] == str(plan2.input_seq)


def test_launch_file_takes_namespace_params_file_and_use_sim_time():
    """launch_ros is not on PyPI: the launch file's arguments reach the Node action."""
    text = open(os.path.join(ROOT, 'launch', 'planner.launch.py')).read()
    for name in ('namespace', 'params_file', 'use_sim_time'):
        assert "DeclareLaunchArgument(\n            '%s'" % name in text, name
        assert "LaunchConfiguration('%s')" % name in text, name
    assert 'namespace=namespace' in text and 'parameters=[params_file]' in text
    assert "['use_sim_time:=', use_sim_time]" in text


# ---------------------------------------------------------------- QoS
def _marker_keys(planner):
    return set(planner.store.markers)


def test_volatile_obstacles_publisher_connects_and_is_applied_once():
    with planner_in_process() as (planner, client):
        # A perception node's publisher with the default QoS: reliable, volatile, depth 10.
        pub = client.node.create_publisher(MarkerArray, 'obstacles', 10)
        assert wait_until(lambda: pub.get_subscription_count() >= 1), 'no match'
        calls = []
        original = planner.store.set_markers
        planner.store.set_markers = lambda *a: (calls.append(a), original(*a))
        pub.publish(MarkerArray(markers=[sphere_marker(1, [30.0, 5.0, 0.0], 0.5)]))
        assert wait_until(lambda: ('test', 1) in _marker_keys(planner))
        # A transient local publisher matches both obstacles subscriptions: each sample
        # reaches the node twice and is applied once.
        latched = client.node.create_publisher(MarkerArray, 'obstacles', node_mod.LATCHED_QOS)
        assert wait_until(lambda: latched.get_subscription_count() >= 2)
        latched.publish(MarkerArray(markers=[sphere_marker(2, [30.0, -5.0, 0.0], 0.5)]))
        assert wait_until(lambda: ('test', 2) in _marker_keys(planner))
        assert wait_idle(planner)
        time.sleep(0.3)   # time for the second copy to arrive
        assert len(calls) == 2, 'one update per message'


def test_late_planner_gets_a_latched_obstacles_message():
    with ros_context() as context:
        publisher_node = rclpy.create_node('mpemda_test_perception', context=context)
        latched = publisher_node.create_publisher(MarkerArray, 'obstacles',
                                                  node_mod.LATCHED_QOS)
        latched.publish(MarkerArray(markers=[sphere_marker(7, [30.0, 5.0, 0.0], 0.5)]))
        with spinning(context, [publisher_node]):
            planner = node_mod.PlannerNode(context=context)
            with spinning(context, [planner]):
                assert wait_until(lambda: ('test', 7) in _marker_keys(planner)), \
                    'the late planner did not get the last latched message'


def test_qos_overrides_change_what_is_offered_over_dds():
    overrides = {'qos_overrides./obstacles.subscription.reliability': 'best_effort',
                 'qos_overrides./joint_trajectory.publisher.durability': 'volatile'}
    with planner_in_process(parameter_overrides=overrides) as (planner, client):
        node = client.node

        def endpoints(get, topic):
            return [e for e in get(topic) if e.node_name == node_mod.NODE_NAME]
        assert wait_until(lambda: len(endpoints(node.get_subscriptions_info_by_topic,
                                                '/obstacles')) == 2)
        reliabilities = sorted(e.qos_profile.reliability for e in endpoints(
            node.get_subscriptions_info_by_topic, '/obstacles'))
        assert reliabilities == sorted([ReliabilityPolicy.BEST_EFFORT,
                                        ReliabilityPolicy.RELIABLE])
        (trajectory_pub,) = endpoints(node.get_publishers_info_by_topic, '/joint_trajectory')
        assert trajectory_pub.qos_profile.durability == DurabilityPolicy.VOLATILE
        (goal_sub,) = endpoints(node.get_subscriptions_info_by_topic, '/goal_pose')
        assert goal_sub.qos_profile.reliability == ReliabilityPolicy.RELIABLE
        # A best effort obstacles publisher now connects too.
        pub = node.create_publisher(MarkerArray, 'obstacles', QoSProfile(
            depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
        assert wait_until(lambda: pub.get_subscription_count() >= 1)
        assert planner.get_parameter(
            'qos_overrides./obstacles.subscription.reliability').value == 'best_effort'
    # One node's overrides stay its own: the shared profiles are as before.
    assert node_mod.LATCHED_QOS.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert shell.OBSTACLES_QOS.reliability == ReliabilityPolicy.RELIABLE
    assert node_mod.STREAM_QOS.reliability == ReliabilityPolicy.RELIABLE


# ---------------------------------------------------------------- parameters
def test_use_sim_time_and_whole_numbers_for_doubles():
    with planner_in_process(parameter_overrides={'feed_speed': 1, 'goal': [20, 0, 0]},
                            args=['--ros-args', '-p', 'setpoint_rate:=10']) as (planner,
                                                                                client):
        # At start-up, from the constructor's overrides and from the command line.
        for name, value in (('feed_speed', 1.0), ('setpoint_rate', 10.0),
                            ('goal', [20.0, 0.0, 0.0])):
            got = client.get_parameter(name)
            assert got == value and type(got) is type(value), name
        assert all(type(v) is float for v in client.get_parameter('goal'))
        assert client.set_parameters(use_sim_time=True)[0].successful
        assert client.get_parameter('use_sim_time') is True
        assert client.set_parameters(use_sim_time=False)[0].successful
        result = client.set_parameters(n=2)[0]    # an integer for a double
        assert result.successful, result.reason
        got = client.get_parameter('n')
        assert got == 2.0 and type(got) is float
        assert planner.store.settings['n'] == 2.0
        # A fraction for an integer stays refused.
        assert not client.set_parameters(num_links=7.5)[0].successful


def _dump(client):
    """Return ``ros2 param dump``'s YAML of the planner (list + get, nested by '.')."""
    names = sorted(client.call(client.node.create_client(
        ListParameters, '%s/list_parameters' % client.planner),
        ListParameters.Request()).result.names)
    values = client.call(client.get_client, GetParameters.Request(names=names)).values
    tree = {}
    for name, value in zip(names, values):
        head, *rest = name.split('.')
        node = tree
        parts = [head] + rest
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = parameter_value_to_python(value)
    return yaml.dump({client.planner: {'ros__parameters': tree}}, default_flow_style=False)


def test_param_load_of_its_own_dump_succeeds(tmp_path):
    """As ros2 param dump and load (Jazzy): only rclpy's read-only QoS parameters refuse."""
    with planner_in_process() as (planner, client):
        path = tmp_path / 'dump.yaml'
        path.write_text(_dump(client))
        before = dict(planner.store.settings)
        # ros2param.api.load_parameter_file: AsyncParameterClient.load_parameter_file, one
        # set_parameters request with every parameter of the file; read-only ones are sent
        # too (ros2 param load prints their failures, and does not skip them).
        params = AsyncParameterClient(client.node, client.planner)
        assert params.wait_for_services(timeout_sec=TIMEOUT)
        future = params.load_parameter_file(str(path), use_wildcard=True)
        assert wait_until(future.done)
        results = future.result().results
        loaded = list(rclpy.parameter.parameter_dict_from_yaml_file(str(path), True))
        assert len(results) == len(loaded) and 'use_sim_time' in loaded
        refused = {name: r.reason for name, r in zip(loaded, results) if not r.successful}
        read_only = {n for n in loaded if planner.describe_parameter(n).read_only}
        assert set(refused) == read_only and all('read-only' in r for r in refused.values())
        assert {n for n in read_only if not n.startswith('qos_overrides.')} == \
            {'start_type_description_service'}   # rclpy's own, as on every node
        assert all(name in loaded for name in parameters.NAMES)
        assert wait_idle(planner)

        def plain(settings):
            return {k: list(v) if hasattr(v, '__len__') and not isinstance(v, str) else v
                    for k, v in settings.items()}
        assert plain(planner.store.settings) == plain(before)


# ---------------------------------------------------------------- ~/plan (GetPlan)
def _get_plan(client, goal, start=None, frame='world'):
    request = GetPlan.Request(goal=pose(goal, frame), tolerance=0.0)
    if start is not None:
        request.start = pose(start, frame)
    return client.call(client.plan_client, request, timeout=3 * TIMEOUT).plan


def test_get_plan_answers_without_changing_the_published_plan():
    # The arm does not move (execution.auto_start false): goal_pose is then planned from the
    # start, as ~/plan is, not as the continuation of a prefix that depends on the time
    # since the startup plan (a CI run took 1.4 s, and the paths differed).
    with planner_in_process(executor_class=MultiThreadedExecutor,
                            parameter_overrides={'execution.auto_start': False}) \
            as (planner, client):
        assert wait_idle(planner) and client.wait('trajectory') is not None
        published, count = planner.store.plan, client.count('path')
        trajectory_count = client.count('trajectory')
        answer = _get_plan(client, GOAL, start=[0.0, 0.0, 0.0])
        path = path_of(answer)
        check_plan(path, GOAL, paper_scene())
        assert answer.header.frame_id == 'world'
        inside = _get_plan(client, INSIDE_OBS1)
        assert len(inside.poses) == 0 and inside.header.frame_id == 'world'
        elsewhere = _get_plan(client, GOAL, start=[1.0, 0.0, 0.0])
        assert len(elsewhere.poses) == 0, 'a start other than the configured one is refused'
        time.sleep(0.3)
        assert client.count('path') == count and client.count('trajectory') == \
            trajectory_count and planner.store.plan is published
        goal, _ = planner.store.goal
        assert np.allclose(goal, [20.0, 0.0, 0.0])
        # The same inputs, the same planner: the path that goal_pose would publish.
        client.publish_goal(GOAL)
        msg = client.wait('path', count, lambda m: np.allclose(path_of(m)[-1], GOAL))
        assert msg is not None and np.allclose(path_of(msg), path)


def test_get_plan_does_not_block_the_topics(monkeypatch):
    """While ~/plan plans, a goal_pose is taken and planned and its path published."""
    real, entered, release = core.plan, threading.Event(), threading.Event()

    def held(problem, cancel):
        if threading.current_thread().name != 'mpemda_planner_worker':   # ~/plan's thread
            entered.set()
            assert release.wait(3 * TIMEOUT)
        return real(problem, cancel)
    # The arm does not move (execution.auto_start false): the goal is planned from the start
    # pose, whatever the load makes of the time before it arrives (on a moving arm it would
    # be a continuation of a prefix that depends on that time). The held ~/plan's budget
    # runs from its request: it must outlast the hold (a loaded machine took 1.6 s).
    with planner_in_process(executor_class=MultiThreadedExecutor,
                            parameter_overrides={'execution.auto_start': False,
                                                 'time_budget': 6 * TIMEOUT}) \
            as (planner, client):
        monkeypatch.setattr(core, 'plan', held)
        assert client.plan_client.wait_for_service(timeout_sec=TIMEOUT)
        default_goal = [20.0, 0.0, 0.0]
        future = client.plan_client.call_async(GetPlan.Request(goal=pose(default_goal)))
        try:
            assert entered.wait(TIMEOUT), '~/plan did not start planning'
            after = client.count('path')
            client.publish_goal(GOAL)
            msg = client.wait('path', after, lambda m: np.allclose(path_of(m)[-1], GOAL),
                              timeout=3 * TIMEOUT)
            assert msg is not None, 'goal_pose waited for ~/plan'
            assert not future.done()
        finally:
            release.set()
        assert wait_until(future.done, 3 * TIMEOUT)
        check_plan(path_of(future.result().plan), default_goal, paper_scene())


def test_get_plan_start_rule():
    start = [0.0, 0.0, 0.0]
    request = type('Request', (), {})()
    request.goal, request.start = pose(GOAL), PoseStamped()
    goal, direction = conv.get_plan_request(request, 'world', start, False)
    assert np.allclose(goal, GOAL) and direction is None       # empty frame: the start
    request.start = pose([conv.PLAN_START_TOLERANCE / 2, 0.0, 0.0])
    assert np.allclose(conv.get_plan_request(request, 'world', start, False)[0], GOAL)
    request.start = pose([2 * conv.PLAN_START_TOLERANCE, 0.0, 0.0])
    with pytest.raises(conv.ConversionError, match='from the configured start'):
        conv.get_plan_request(request, 'world', start, False)
    request.start = pose([0.0, 0.0, 0.0], frame='map')
    with pytest.raises(conv.ConversionError, match="'map'"):
        conv.get_plan_request(request, 'world', start, False)
    request.start, request.goal = PoseStamped(), pose([np.nan, 0.0, 0.0])
    with pytest.raises(conv.ConversionError, match='goal has a non-finite position'):
        conv.get_plan_request(request, 'world', start, False)


# ---------------------------------------------------------------- ~/cancel, --help
def test_diagnostics_after_cancel_describe_the_published_plan(monkeypatch):
    with planner_in_process() as (planner, client):
        assert wait_idle(planner)
        assert client.wait('diagnostics') is not None, 'diagnostics not matched'
        published = planner.store.plan
        started = threading.Event()

        def until_cancelled(problem, cancel):
            # A plan that runs until ~/cancel, with values unlike the published plan's.
            started.set()
            while not cancel():
                time.sleep(0.01)
            return PlanResult(status=PlanStatus.CANCELLED, reason='cancelled', variant='VS1',
                              n=9.0, planning_ms=1234.0)
        monkeypatch.setattr(core, 'plan', until_cancelled)
        diag = client.count('diagnostics')
        client.call(client.replan_client, Trigger.Request())
        assert started.wait(TIMEOUT)
        assert client.call(client.cancel_client, Trigger.Request()).success
        status = client.wait_diagnostic(diag, 'CANCELLED')
        assert status is not None and planner.store.plan is published
        got = status_values(status)
        expected = conv.diagnostics_values(conv.diagnostics_msg(
            'OK', '', planning.diagnostic_values(None, published, False)))
        for key in ('status', 'variant', 'n', 'planning_ms', 'J100', 'P_long',
                    'plan_input_seq', 'plan_goal_stamp_ns'):
            assert got[key] == expected[key], key
        assert (got['status'], got['variant']) == ('SUCCEEDED', 'ES3')


@pytest.mark.parametrize('module, flag', [('mpemda_ros.node', '--help'),
                                          ('mpemda_ros.node', '-h'),
                                          ('mpemda_ros.node.managed', '--help')])
def test_help_prints_the_parameters_and_exits_0(module, flag):
    code = ('import sys; from %s import main; sys.exit(main())' % module
            if module.endswith('managed') else None)
    command = [sys.executable, '-c', code, flag] if code else \
        [sys.executable, '-m', module, flag]
    env = dict(os.environ, PYTHONPATH=ROOT)
    out = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    program = 'managed_planner' if code else 'planner'
    assert out.stdout == parameters.help_text(program)
    assert all('  %s (' % name in out.stdout for name in parameters.NAMES)


def test_help_does_not_start_ros(capsys):
    assert shell.main(['planner', '--help', '--ros-args', '-p', 'n:=2.0'],
                      exit_process=False) == 0
    assert 'psi_limit_deg (double, default 42.5)' in capsys.readouterr().out
    assert not rclpy.ok()
    assert shell.wants_help(['planner', '--ros-args', '-h']) is False
