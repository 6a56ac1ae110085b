"""
The floor of the node's start-up: what any rclpy node with the planner's interface pays.

A node with the planner's publishers, subscriptions, services and a parameter table of the
same size, its message packages, numpy and PyYAML imported, that publishes a fixed
latched ``planned_path`` at once and logs the line that ``bench_startup.py`` waits for.
Nothing of mpemda_ros is imported: the difference between the planner and this process
is the part of the start-up that the planner's own code costs.
"""

import os
import signal
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from nav_msgs.srv import GetPlan
import numpy as np  # noqa: F401  (the planner imports it; its cost belongs to the floor)
import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray
import yaml  # noqa: F401  (the planner reads its scene file with it)

#: About as many parameters as the planner declares.
PARAMETERS = 60


def main() -> None:
    """Create the interface, publish one path, wait for SIGINT."""
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    rclpy.init()
    node = Node('mpemda_planner')
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    publishers = {}
    for msg_type, topic, qos in (
            (Path, 'planned_path', latched), (JointTrajectory, 'joint_trajectory', latched),
            (MarkerArray, 'planner_markers', latched), (JointState, 'joint_setpoints', 10),
            (Float64MultiArray, 'cable_commands', 10), (DiagnosticArray, '/diagnostics', 10),
            (String, 'robot_description', latched), (JointState, 'joint_states', 10)):
        publishers[topic] = node.create_publisher(msg_type, topic, qos)
    for msg_type, topic in ((PoseStamped, 'goal_pose'), (MarkerArray, 'obstacles'),
                            (PointCloud2, 'obstacle_cloud')):
        node.create_subscription(msg_type, topic, lambda msg: None, 10)
    for srv_type, name in ((Trigger, '~/replan'), (Trigger, '~/cancel'), (GetPlan, '~/plan')):
        node.create_service(srv_type, name, lambda request, response: response)
    for index in range(PARAMETERS):
        node.declare_parameter('parameter_%d' % index, 1.0)
    path = Path()
    path.header.frame_id = 'world'
    path.poses = [PoseStamped() for _ in range(3)]
    publishers['planned_path'].publish(path)
    node.get_logger().info('plan SUCCEEDED: the floor process')
    while not stop:
        rclpy.spin_once(node, timeout_sec=0.1)
    node.destroy_node()
    rclpy.try_shutdown()
    time.sleep(0.0)
    os._exit(0)


if __name__ == '__main__':
    main()
