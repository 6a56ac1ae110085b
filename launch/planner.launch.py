"""
Start the mpemda_planner node with the installed config/planner.yaml.

Arguments: ``namespace`` (e.g. ``arm1``: one planner per arm, each with its own topics and
services), ``params_file`` and ``use_sim_time``. The file's parameters are under the key
``/**``: they also reach the node when it runs in a namespace or is renamed.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Describe the planner node: namespace, parameter file and use_sim_time from arguments."""
    share = get_package_share_directory('mpemda_ros')
    namespace = LaunchConfiguration('namespace')
    params_file = LaunchConfiguration('params_file')
    use_sim_time = LaunchConfiguration('use_sim_time')
    return LaunchDescription([
        DeclareLaunchArgument(
            'namespace', default_value='',
            description='namespace of the node, its topics and services (e.g. arm1)'),
        DeclareLaunchArgument(
            'params_file',
            default_value=os.path.join(share, 'config', 'planner.yaml'),
            description='ROS parameter file of the planner node'),
        DeclareLaunchArgument(
            'use_sim_time', default_value='false',
            description='use the /clock topic (simulation) as the node clock'),
        Node(
            package='mpemda_ros',
            executable='planner',
            name='mpemda_planner',
            namespace=namespace,
            output='screen',
            parameters=[params_file],
            # After the params file on the command line: this argument wins over a
            # use_sim_time in the file.
            ros_arguments=['-p', ['use_sim_time:=', use_sim_time]],
            emulate_tty=True,
        ),
    ])
