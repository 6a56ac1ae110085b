"""
The managed planner over real DDS, driven as nav2_lifecycle_manager drives its servers.

A client calls ``~/change_state`` and ``~/get_state`` (lifecycle_msgs) through
configure -> activate -> deactivate -> cleanup and checks what the node publishes and
plans in each state.
"""

import os
import signal
import subprocess
import sys
import tempfile
import time

from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from mpemda_ros.node.managed import ManagedPlannerNode
import numpy as np
import pytest
from rclpy.executors import MultiThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from ros_helpers import (check_plan, Client, paper_scene, path_of, ros_context, spinning,
                         TIMEOUT, wait_idle, wait_until)

GOAL = [19.0, 0.5, 0.5]


def _change(client, change, transition):
    request = ChangeState.Request(transition=Transition(id=transition))
    return client.call(change, request).success


def _state(client, get):
    return client.call(get, GetState.Request()).current_state.id


def test_managed_planner_plans_only_while_active():
    with ros_context() as context:
        planner = ManagedPlannerNode(context=context)
        client = Client(context)
        change = client.node.create_client(ChangeState, '%s/change_state' % client.planner)
        get = client.node.create_client(GetState, '%s/get_state' % client.planner)
        with spinning(context, [planner, client.node], MultiThreadedExecutor):
            assert _state(client, get) == State.PRIMARY_STATE_UNCONFIGURED
            assert planner.store is None and planner.worker is None
            # A transition the state does not have is refused; the node stays as it is.
            assert not _change(client, change, Transition.TRANSITION_ACTIVATE)
            assert _state(client, get) == State.PRIMARY_STATE_UNCONFIGURED
            # Parameters can be set while unconfigured; configure takes them.
            assert client.set_parameters(feed_speed=1.0)[0].successful

            assert _change(client, change, Transition.TRANSITION_CONFIGURE)
            assert _state(client, get) == State.PRIMARY_STATE_INACTIVE
            assert planner.store.settings['feed_speed'] == 1.0
            assert client.wait_matched(), 'topics and services exist once configured'
            # Inactive: inputs are kept, nothing is planned or published.
            client.publish_goal(GOAL)
            assert wait_until(lambda: np.allclose(planner.store.goal[0], GOAL))
            time.sleep(0.5)
            assert planner.store.plan is None and planner.worker is None
            assert client.count('path') == client.count('diagnostics') == 0

            assert _change(client, change, Transition.TRANSITION_ACTIVATE)
            assert _state(client, get) == State.PRIMARY_STATE_ACTIVE
            # Active: the goal that came while inactive is planned and published.
            msg = client.wait('path', 0, lambda m: np.allclose(path_of(m)[-1], GOAL),
                              timeout=3 * TIMEOUT)
            assert msg is not None
            check_plan(path_of(msg), GOAL, paper_scene())
            assert client.wait('diagnostics') is not None and wait_idle(planner)

            assert _change(client, change, Transition.TRANSITION_DEACTIVATE)
            assert _state(client, get) == State.PRIMARY_STATE_INACTIVE
            assert not planner.worker_alive()
            paths, statuses = client.count('path'), client.count('diagnostics')
            client.publish_goal([20.0, 0.0, 0.0])
            time.sleep(1.5)   # more than the 1 Hz diagnostics repeat
            assert client.count('path') == paths and client.count('diagnostics') == statuses

            assert _change(client, change, Transition.TRANSITION_CLEANUP)
            assert _state(client, get) == State.PRIMARY_STATE_UNCONFIGURED
            assert planner.store is None
            assert wait_until(lambda: client.goal_pub.get_subscription_count() == 0), \
                'the subscriptions are destroyed'
            # And it can be configured again.
            assert _change(client, change, Transition.TRANSITION_CONFIGURE)
            assert _state(client, get) == State.PRIMARY_STATE_INACTIVE


def test_configure_fails_on_a_bad_scene_file():
    """Start-up values are checked at configure: the transition fails, still unconfigured."""
    with ros_context() as context:
        planner = ManagedPlannerNode(context=context, parameter_overrides=[
            Parameter('scene_file', value='/nonexistent/scene.yaml')])
        try:
            assert planner.trigger_configure() == TransitionCallbackReturn.FAILURE
            assert planner.store is None
            assert planner._state_machine.current_state[1] == 'unconfigured'
        finally:
            planner.destroy_node()


def _first_response(client, service, request, attempts=10):
    """Return the response of a call without effect, retried until one arrives."""
    for _ in range(attempts):
        future = service.call_async(request)
        if wait_until(future.done, timeout=2.0):
            return future.result()
    raise AssertionError('no response from %s' % service.srv_name)


def test_the_installed_managed_planner_runs_the_lifecycle():
    """``ros2 run mpemda_ros managed_planner``: the launcher in lib/mpemda_ros, over DDS."""
    launcher = os.path.join(sys.prefix, 'lib', 'mpemda_ros', 'managed_planner')
    if not os.path.exists(launcher):
        pytest.skip('managed_planner not installed (run scripts/bootstrap.sh)')
    with ros_context() as context:
        client = Client(context)
        change = client.node.create_client(ChangeState, '%s/change_state' % client.planner)
        get = client.node.create_client(GetState, '%s/get_state' % client.planner)
        process = subprocess.Popen([launcher], cwd=tempfile.gettempdir(),
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            with spinning(context, [client.node]):
                _drive_installed(client, change, get)
            process.send_signal(signal.SIGTERM)
            _, stderr = process.communicate(timeout=10.0)
            assert process.returncode == 0, stderr
            assert 'Traceback' not in stderr
        except AssertionError as error:
            # Say whether the process still ran, and what it printed.
            alive = process.poll() is None
            if alive:
                process.kill()
            _, stderr = process.communicate()
            raise AssertionError('%s\n(managed_planner %s; its stderr:)\n%s' % (
                error, 'was running' if alive else 'had exited with %s' % process.returncode,
                stderr)) from error
        finally:
            if process.poll() is None:
                process.kill()
                process.communicate()


def _drive_installed(client, change, get):
    """Drive the installed managed planner through its lifecycle (see the test above)."""
    assert change.wait_for_service(timeout_sec=3 * TIMEOUT)
    # A service is "ready" once the client's requests reach it; its responses may still be
    # dropped until the reply channel is matched too: retry calls without effect
    # (get_state; activate, not available while unconfigured).
    assert _first_response(client, get, GetState.Request()).current_state.id == \
        State.PRIMARY_STATE_UNCONFIGURED
    assert not _first_response(client, change, ChangeState.Request(
        transition=Transition(id=Transition.TRANSITION_ACTIVATE))).success
    assert _change(client, change, Transition.TRANSITION_CONFIGURE)
    assert _change(client, change, Transition.TRANSITION_ACTIVATE)
    msg = client.wait('path', 0, timeout=3 * TIMEOUT)
    assert msg is not None
    check_plan(path_of(msg), [20.0, 0.0, 0.0], paper_scene())
    assert _change(client, change, Transition.TRANSITION_DEACTIVATE)
    assert _state(client, get) == State.PRIMARY_STATE_INACTIVE
