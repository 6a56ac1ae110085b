"""
The URDF of the follow-the-leader arm (``robot_description``), as a pure function.

The kinematic chain reproduces :func:`mpemda_ros.follow.forward_kinematics` (Eq. 1):

* ``base_feed`` (prismatic, axis +X) moves the platform on its rail through the start
  point: its value is joint 0's x coordinate ``base_x`` (the ``base_feed`` setpoint of
  joint_setpoints), so the joint's origin is ``(0, start_y, start_z)``.
* Link i hangs on a universal joint of two revolute joints, ``link<i>_yaw`` about the
  local z axis (alpha_i) and then ``link<i>_pitch`` about the new y axis (theta_i), with a
  massless link ``link<i>_yaw_link`` between them: ``R_i = R_{i-1} Rz(alpha_i)
  Ry(theta_i)``, and link i runs along its own +x from joint i-1 to joint i.
* Joint i (the yaw joint of link i+1, for the tip the fixed joint ``tip_joint``) sits at
  ``(L, 0, 0)`` in link i's frame, so the frame of link i is at joint i-1 and ``tip`` at
  joint N.

Joint names are :func:`mpemda_ros.follow.joint_names`, so joint_setpoints and joint_states
drive it as they are. Limits: the revolute joints at +-psi_limit (``cos psi = cos alpha cos
theta`` bounds both angles by psi), the rail from the initial pose (feed 0, ``base_x =
start_x - N L``) to the end of the straight feed (``start_x + straight_length``), which a
motion with ``platform_ok`` never passes.
"""

import html
import math
from typing import List, Sequence

from mpemda_ros import follow

#: Name of the robot element.
ROBOT_NAME = 'mpemda_arm'
#: Link frame of the platform on the rail, and of the frame at the tip (joint N).
PLATFORM_LINK = 'platform'
TIP_LINK = 'tip'


def quoteattr(text: str) -> str:
    """Return ``text`` as a quoted XML attribute value (xml.sax.saxutils pulls in urllib)."""
    return '"%s"' % html.escape(str(text), quote=True)


def _num(value: float) -> str:
    """Return ``value`` as the shortest text that reads back to the same double."""
    return repr(float(value))


def _xyz(x: float, y: float, z: float) -> str:
    return ' '.join(_num(v) for v in (x, y, z))


def yaw_link(index: int) -> str:
    """Return the name of the massless link between the yaw and pitch joints of link i."""
    return 'link%d_yaw_link' % index


def link_name(index: int) -> str:
    """Return the name of link i (1-based), whose frame sits at joint i-1."""
    return 'link%d' % index


def link_frames(num_links: int) -> List[str]:
    """
    Return the link frames at joints 0..N: ``platform``, link2 ... linkN, ``tip``.

    Frame k is at joint k (the platform at joint 0; link k+1 starts at joint k).
    """
    return [PLATFORM_LINK] + [link_name(i) for i in range(2, num_links + 1)] + [TIP_LINK]


def robot_description(num_links: int, link_length: float, psi_limit_deg: float,
                      start: Sequence[float] = (0.0, 0.0, 0.0), straight_length: float = 7.0,
                      root_link: str = 'world', link_radius: float = 0.0) -> str:
    """
    Return the URDF (XML text) of the arm of ``num_links`` links of ``link_length``.

    Parameters
    ----------
    num_links : int
        N, the number of links.
    link_length : float
        L, the length of one link.
    psi_limit_deg : float
        The joint limit psi_limit (deg): each revolute joint is limited to it.
    start : sequence of float
        The start point; the rail runs through it along +X.
    straight_length : float
        The platform's straight feed beyond the start (the rail's end).
    root_link : str
        The root of the tree, the planning frame (``frame_id``).
    link_radius : float
        Radius of the visual cylinders; 0 takes ``link_length / 20``.

    """
    arm = follow.ArmModel(num_links=num_links, link_length=float(link_length))
    limit = math.radians(float(psi_limit_deg))
    if not (0.0 < limit <= math.pi):
        raise ValueError('psi_limit_deg must be in (0, 180], got %r' % (psi_limit_deg,))
    sx, sy, sz = (float(v) for v in start)
    length = arm.link_length
    radius = float(link_radius) or length / 20.0
    if not (math.isfinite(sx + sy + sz + straight_length + radius) and radius > 0):
        raise ValueError('start, straight_length and link_radius must be finite')
    lines = ['<?xml version="1.0"?>', '<robot name=%s>' % quoteattr(ROBOT_NAME),
             '  <material name="link_grey"><color rgba="0.6 0.6 0.65 1.0"/></material>',
             '  <link name=%s/>' % quoteattr(root_link)]

    def link(name: str, visual: str = '') -> None:
        lines.append('  <link name=%s>%s</link>' % (quoteattr(name), visual))

    def joint(name: str, kind: str, parent: str, child: str, origin: str, axis: str = '',
              lower: float = 0.0, upper: float = 0.0) -> None:
        body = '<parent link=%s/><child link=%s/><origin xyz="%s" rpy="0 0 0"/>' % (
            quoteattr(parent), quoteattr(child), origin)
        if kind != 'fixed':
            # effort and velocity are required by the URDF schema; the planner sets none.
            body += '<axis xyz="%s"/><limit lower="%s" upper="%s" effort="0" velocity="0"/>' \
                % (axis, _num(lower), _num(upper))
        lines.append('  <joint name=%s type="%s">%s</joint>' % (quoteattr(name), kind, body))

    names = follow.joint_names(arm.num_links)
    half = 2.0 * radius
    link(PLATFORM_LINK, '<visual><geometry><box size="%s"/></geometry>'
         '<material name="link_grey"/></visual>' % _xyz(half, 3 * half, 3 * half))
    joint(names[0], 'prismatic', root_link, PLATFORM_LINK, _xyz(0.0, sy, sz), '1 0 0',
          sx - arm.arm_length, sx + float(straight_length))
    # A cylinder's axis is its z: turned onto x by pitch pi/2 and centred on the link.
    cylinder = ('<visual><origin xyz="%s" rpy="0 %s 0"/><geometry><cylinder radius="%s" '
                'length="%s"/></geometry><material name="link_grey"/></visual>'
                % (_xyz(length / 2.0, 0.0, 0.0), _num(math.pi / 2.0), _num(radius),
                   _num(length)))
    parent, offset = PLATFORM_LINK, _xyz(0.0, 0.0, 0.0)
    for i in range(1, arm.num_links + 1):
        link(yaw_link(i))
        link(link_name(i), cylinder)
        joint(names[2 * i - 1], 'revolute', parent, yaw_link(i), offset, '0 0 1', -limit,
              limit)
        joint(names[2 * i], 'revolute', yaw_link(i), link_name(i), _xyz(0.0, 0.0, 0.0),
              '0 1 0', -limit, limit)
        parent, offset = link_name(i), _xyz(length, 0.0, 0.0)
    link(TIP_LINK)
    joint('tip_joint', 'fixed', parent, TIP_LINK, offset)
    lines.append('</robot>')
    return '\n'.join(lines) + '\n'
