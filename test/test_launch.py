"""
launch/planner.launch.py under launch_testing: the node starts, plans, and stops cleanly.

launch, launch_ros and launch_testing come with a ROS install (``colcon test`` runs this
file through launch_testing's pytest plugin); they are not on PyPI, so in the venv of
scripts/bootstrap.sh this module skips with the reason. The launch file resolves the package
through the ament index: AMENT_PREFIX_PATH must hold its prefix (colcon sets it).
"""

import os
import threading
import unittest

import pytest

_MISSING = 'launch_testing and launch_ros are not installed (a ROS install has them; not on PyPI)'
launch_testing = pytest.importorskip('launch_testing', reason=_MISSING)
pytest.importorskip('launch_ros', reason=_MISSING)

import launch  # noqa: E402,I100  (only where launch_testing is)
from launch.actions import IncludeLaunchDescription  # noqa: E402
from launch.launch_description_sources import PythonLaunchDescriptionSource  # noqa: E402
import launch_testing.actions  # noqa: E402
import launch_testing.asserts  # noqa: E402
from mpemda_ros import node as node_mod  # noqa: E402
from nav_msgs.msg import Path  # noqa: E402
import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
import ros_helpers  # noqa: E402
from std_msgs.msg import String  # noqa: E402

if ros_helpers.package_prefix() is None:
    pytest.skip('mpemda_ros is not in the ament index (AMENT_PREFIX_PATH): the launch file '
                'finds its executable and parameter file there', allow_module_level=True)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMEOUT = 60.0


@pytest.mark.launch_test
def generate_test_description():
    """Include the package's launch file as a user runs it, with its default parameters."""
    source = PythonLaunchDescriptionSource(os.path.join(ROOT, 'launch', 'planner.launch.py'))
    return launch.LaunchDescription([IncludeLaunchDescription(source),
                                     launch_testing.actions.ReadyToTest()])


class TestPlannerLaunch(unittest.TestCase):
    """While the launch runs: the startup plan, its path and the robot description."""

    def test_the_startup_plan_succeeds(self, proc_output):
        """The node logs its startup plan of the paper scene."""
        proc_output.assertWaitFor('plan SUCCEEDED', timeout=TIMEOUT)

    def test_path_and_robot_description_reach_a_client(self):
        """planned_path and robot_description (both latched) reach a client that joins."""
        context = rclpy.Context()
        rclpy.init(context=context)
        client = rclpy.create_node('mpemda_launch_test_client', context=context)
        received = {'path': threading.Event(), 'description': threading.Event()}
        client.create_subscription(Path, 'planned_path',
                                   lambda _: received['path'].set(), node_mod.LATCHED_QOS)
        client.create_subscription(String, 'robot_description',
                                   lambda _: received['description'].set(),
                                   node_mod.LATCHED_QOS)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(client)
        thread = threading.Thread(target=executor.spin, daemon=True)
        thread.start()
        try:
            self.assertTrue(received['path'].wait(TIMEOUT), 'no planned_path')
            self.assertTrue(received['description'].wait(TIMEOUT), 'no robot_description')
        finally:
            executor.shutdown(timeout_sec=1.0)
            thread.join(2.0)
            client.destroy_node()
            rclpy.try_shutdown(context=context)


@launch_testing.post_shutdown_test()
class TestPlannerLaunchShutdown(unittest.TestCase):
    """After the launch is shut down (SIGINT to the node): a clean exit."""

    def test_exit_code_is_zero(self, proc_info):
        """The node exits with code 0."""
        launch_testing.asserts.assertExitCodes(proc_info)
