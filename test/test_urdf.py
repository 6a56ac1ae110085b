"""
The URDF of the arm reproduces follow.forward_kinematics (Eq. 1), and the node serves it.

The truth is an independent URDF library (pytransform3d's UrdfTransformManager): it parses
the text and chains the joints' transforms itself. Its frames at the setpoints of a planned
motion of the paper scene must be the joints and link axes of
:func:`mpemda_ros.follow.forward_kinematics` to 1e-9. Over DDS: ``robot_description``
reaches a subscriber that joins late, and ``joint_states`` carries the URDF's joints.
"""

import math
import threading
import xml.etree.ElementTree as ET

from mpemda_ros import follow, node as node_mod, urdf
from mpemda_ros.pipeline import plan
from mpemda_ros.problem import PlanStatus
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from ros_helpers import planner_in_process, TIMEOUT, wait_idle, wait_until
from sensor_msgs.msg import JointState
from std_msgs.msg import String

transform_manager = pytest.importorskip(
    'pytransform3d.urdf', reason='pytransform3d (the test extra) is not installed')

TOL = 1e-9


@pytest.fixture(scope='module')
def paper_motion(paper_problem):
    """Return the planned path of the paper scene (PlannerConfig's defaults) and its motion."""
    result = plan(paper_problem)
    assert result.status == PlanStatus.SUCCEEDED
    config = paper_problem.config
    arm = follow.ArmModel(num_links=config.robot.num_links, link_length=config.robot.link_length)
    motion = follow.compute_motion(result.path, arm, paper_problem.straight_length)
    return paper_problem, arm, motion


def _manager(text):
    manager = transform_manager.UrdfTransformManager()
    manager.load_urdf(text)
    return manager


def _joints_of(root):
    return {j.get('name'): j for j in root.iter('joint')}


def test_urdf_structure_names_and_limits():
    """Joints as follow.joint_names plus the fixed tip, limits from psi_limit and the rail."""
    text = urdf.robot_description(4, 1.5, 40.0, start=(1.0, -2.0, 0.5), straight_length=6.0,
                                  root_link='map')
    root = ET.fromstring(text)
    joints = _joints_of(root)
    movable = [name for name, j in joints.items() if j.get('type') != 'fixed']
    assert movable == follow.joint_names(4)
    assert [name for name, j in joints.items() if j.get('type') == 'fixed'] == ['tip_joint']
    rail = joints['base_feed']
    assert rail.get('type') == 'prismatic'
    assert rail.find('parent').get('link') == 'map'
    assert rail.find('axis').get('xyz') == '1 0 0'
    assert float(rail.find('limit').get('lower')) == 1.0 - 4 * 1.5
    assert float(rail.find('limit').get('upper')) == 1.0 + 6.0
    for name in movable[1:]:
        limit = joints[name].find('limit')
        assert joints[name].get('type') == 'revolute'
        assert float(limit.get('lower')) == -math.radians(40.0)
        assert float(limit.get('upper')) == math.radians(40.0)
        assert joints[name].find('axis').get('xyz') == ('0 0 1' if name.endswith('_yaw')
                                                        else '0 1 0')
    links = {link.get('name') for link in root.iter('link')}
    assert set(urdf.link_frames(4)) <= links
    # Every link is the child of exactly one joint except the root: one tree.
    children = [j.find('child').get('link') for j in joints.values()]
    assert sorted(children) == sorted(links - {'map'})
    cylinders = root.findall('./link/visual/geometry/cylinder')
    assert len(cylinders) == 4 and all(float(c.get('length')) == 1.5 for c in cylinders)


@pytest.mark.parametrize('bad', [{'num_links': 0}, {'link_length': -1.0},
                                 {'psi_limit_deg': 0.0}, {'psi_limit_deg': 200.0},
                                 {'straight_length': math.inf}])
def test_urdf_rejects_bad_arms(bad):
    """An arm that follow.ArmModel refuses, or a limit outside (0, 180] deg, is refused."""
    args = {'num_links': 3, 'link_length': 2.0, 'psi_limit_deg': 30.0}
    args.update(bad)
    with pytest.raises(ValueError):
        urdf.robot_description(**args)


def _check_frames(manager, names, positions, joints, root_link):
    """Set one setpoint; assert the frames sit at the joints with the link axes as x."""
    for name, value in zip(names, positions):
        manager.set_joint(name, float(value))
    num_links = len(joints) - 1
    for k, frame in enumerate(urdf.link_frames(num_links)):
        pose = manager.get_transform(frame, root_link)
        np.testing.assert_allclose(pose[:3, 3], joints[k], rtol=0, atol=TOL)
    for i in range(1, num_links + 1):
        pose = manager.get_transform(urdf.link_name(i), root_link)
        axis = (joints[i] - joints[i - 1]) / np.linalg.norm(joints[i] - joints[i - 1])
        np.testing.assert_allclose(pose[:3, 0], axis, rtol=0, atol=TOL)


def test_urdf_chain_matches_forward_kinematics_along_the_paper_motion(paper_motion):
    """At every setpoint of the planned paper motion the URDF frames are Eq. 1's joints."""
    problem, arm, motion = paper_motion
    config = problem.config
    text = urdf.robot_description(arm.num_links, arm.link_length, config.robot.psi_limit_deg,
                                  start=problem.start, straight_length=problem.straight_length)
    manager = _manager(text)
    positions = motion.positions
    fk = follow.forward_kinematics(motion.base_x, motion.alpha, motion.theta,
                                   arm.link_length, start=problem.start)
    # The motion's own joints are the same chain (its angles were read from them).
    np.testing.assert_allclose(fk, motion.joints, rtol=0, atol=1e-9)
    # Every setpoint is inside the URDF's limits (the library would clip it otherwise).
    assert np.all(np.abs(positions[:, 1:]) <= math.radians(config.robot.psi_limit_deg))
    # 120 setpoints spread over the motion and the one of its largest deflection (the
    # library's Python chain takes ~20 ms a setpoint).
    psi = np.arccos(np.clip(np.cos(motion.alpha) * np.cos(motion.theta), -1.0, 1.0))
    picks = set(np.linspace(0, len(positions) - 1, 120).astype(int).tolist())
    picks.add(int(np.argmax(psi.max(axis=1))))
    for index in sorted(picks):
        _check_frames(manager, motion.joint_names, positions[index], fk[index], 'world')


def test_urdf_chain_matches_forward_kinematics_off_axis_start():
    """Random angles within the limits, a start off the origin: the same frames."""
    rng = np.random.default_rng(7)
    num_links, length, limit = 5, 0.7, 35.0
    start = (0.3, -1.2, 2.5)
    manager = _manager(urdf.robot_description(num_links, length, limit, start=start,
                                              root_link='base'))
    bound = math.radians(limit) / math.sqrt(2.0)
    alpha = rng.uniform(-bound, bound, (20, num_links))
    theta = rng.uniform(-bound, bound, (20, num_links))
    base_x = rng.uniform(start[0] - num_links * length, start[0] + 7.0, 20)
    fk = follow.forward_kinematics(base_x, alpha, theta, length, start=start)
    positions = np.empty((20, 1 + 2 * num_links))
    positions[:, 0], positions[:, 1::2], positions[:, 2::2] = base_x, alpha, theta
    for index in range(20):
        _check_frames(manager, follow.joint_names(num_links), positions[index], fk[index],
                      'base')


@pytest.fixture(scope='module')
def ros():
    """Yield (planner node, client) spinning in one executor thread of a private context."""
    with planner_in_process() as pair:
        yield pair


def _late_subscriber(context, topic, kind, qos):
    """Return (node, received messages) of a fresh subscriber on ``topic``."""
    node = rclpy.create_node('mpemda_urdf_test_%s' % topic, context=context)
    received = []
    cond = threading.Condition()

    def store(msg):
        with cond:
            received.append(msg)
            cond.notify_all()
    node.create_subscription(kind, topic, store, qos)
    return node, received


def test_robot_description_reaches_a_late_subscriber_and_follows_num_links(ros):
    """A subscriber that joins after the start gets the URDF; num_links republishes it."""
    planner, client = ros
    context = planner.context
    executor = SingleThreadedExecutor(context=context)
    node, received = _late_subscriber(context, 'robot_description', String,
                                      node_mod.LATCHED_QOS)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        assert wait_until(lambda: len(received) >= 1, TIMEOUT), 'no robot_description'
        settings = planner.store.settings
        num_links = int(settings['num_links'])
        root = ET.fromstring(received[0].data)
        movable = [j.get('name') for j in root.iter('joint') if j.get('type') != 'fixed']
        assert movable == follow.joint_names(num_links)
        assert received[0].data == urdf.robot_description(
            num_links, float(settings['link_length']), float(settings['psi_limit_deg']),
            settings['start'], float(settings['straight_length']), str(settings['frame_id']))
        after = client.count('path')
        assert all(r.successful for r in client.set_parameters(num_links=num_links + 1))
        try:
            assert wait_until(lambda: len(received) >= 2, TIMEOUT), 'no new description'
            root = ET.fromstring(received[-1].data)
            movable = [j.get('name') for j in root.iter('joint') if j.get('type') != 'fixed']
            assert movable == follow.joint_names(num_links + 1)
            client.wait('path', after, timeout=3 * TIMEOUT)
        finally:
            assert all(r.successful for r in client.set_parameters(num_links=num_links))
            client.wait('path', after + 1, timeout=3 * TIMEOUT)
    finally:
        executor.shutdown(timeout_sec=1.0)
        thread.join(2.0)
        node.destroy_node()


def test_joint_states_carry_the_urdf_joints_and_the_setpoints(ros):
    """joint_states: the URDF's joint names, the same positions as joint_setpoints."""
    planner, client = ros
    # The plan of the current parameters streams (not one of an earlier num_links).
    assert wait_idle(planner)
    context = planner.context
    executor = SingleThreadedExecutor(context=context)
    node, received = _late_subscriber(context, 'joint_states', JointState, 10)
    description, texts = _late_subscriber(context, 'robot_description', String,
                                          node_mod.LATCHED_QOS)
    executor.add_node(node)
    executor.add_node(description)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        assert wait_until(lambda: texts and len(received) >= 3, TIMEOUT), 'no joint_states'
        root = ET.fromstring(texts[-1].data)
        movable = [j.get('name') for j in root.iter('joint') if j.get('type') != 'fixed']
        stamps = {}
        for _, msg in list(client.received['setpoints']):
            stamps[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = msg
        matched = 0
        for msg in list(received):
            assert list(msg.name) == movable
            twin = stamps.get((msg.header.stamp.sec, msg.header.stamp.nanosec))
            if twin is not None:
                assert list(twin.position) == list(msg.position)
                matched += 1
        assert matched, 'no joint_states message had a joint_setpoints twin'
    finally:
        executor.shutdown(timeout_sec=1.0)
        thread.join(2.0)
        node.destroy_node()
        description.destroy_node()
