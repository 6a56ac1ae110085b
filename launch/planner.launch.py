"""
Start the mpemda_planner node with the installed config/planner.yaml.

The file's parameters are under the key ``/**``: they also reach the node when this launch
file is included under a namespace or the node is renamed.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Describe the planner node with its parameter file (overridable by params_file:=...)."""
    share = get_package_share_directory('mpemda_ros')
    params_file = LaunchConfiguration('params_file')
    return LaunchDescription([
        DeclareLaunchArgument(
            'params_file',
            default_value=os.path.join(share, 'config', 'planner.yaml'),
            description='ROS parameter file of the planner node'),
        Node(
            package='mpemda_ros',
            executable='planner',
            name='mpemda_planner',
            output='screen',
            parameters=[params_file],
            emulate_tty=True,
        ),
    ])
