"""The managed planner over real DDS, driven as nav2_lifecycle_manager drives its servers.

A client calls ``~/change_state`` and ``~/get_state`` (lifecycle_msgs) through
configure -> activate -> deactivate -> cleanup and checks what the node publishes and
plans in each state.
"""

import time

from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
import numpy as np
from rclpy.executors import MultiThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter

from mpemda_ros.node.managed import ManagedPlannerNode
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
