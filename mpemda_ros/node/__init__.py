"""
The ROS 2 node ``mpemda_planner``: the MPE-MDA planner as a component of a robot stack.

Run it with ``ros2 run mpemda_ros planner``, the console script ``planner`` or
``python -m mpemda_ros.node``. The ROS interface (topics, QoS, services, parameters) is
tabled in docs/interface.md.

Modules, from the inputs to the messages:

``parameters``
    The parameter table (names, defaults, descriptions, ranges), its declaration and
    validation; the one source of config/planner.yaml.
``inputs``
    The newest inputs (goal, marker obstacles, cloud, base scene, parameters), their
    sequence numbers and the rule that makes a running plan stale (plain Python).
``planning``
    One request of the worker from the inputs to the outcome: validity check, goal check,
    plan, motion, invariants, cables, the published :class:`~planning.Plan` and the
    diagnostics values (plain Python; messages are built by the shell).
``core``
    The one import of the planning core that the node calls.
``worker``
    The planning thread and its garbage collection policy.
``shell``
    The rclpy node: publishers, subscriptions, services, timers, parameter callbacks, and
    :func:`main` with the process-level shutdown.
``managed``
    The same node as a lifecycle (managed) node, the executable ``managed_planner``.
"""

from mpemda_ros.node.planning import FEED_STEP  # noqa: F401  (re-exported)
from mpemda_ros.node.shell import (  # noqa: F401  (re-exported)
    GOAL_QOS, LATCHED_QOS, main, NODE_NAME, PlannerNode, STREAM_QOS)
