"""
The node's ROS parameters: one table of names, defaults, descriptions and ranges.

:data:`PARAMETERS` is the single source of the node's parameters. The defaults of the
planner's parameters are not written here: they are the field defaults of
:class:`~mpemda_ros.problem.PlannerConfig` (the paper's values), and those of ``cables.*``
the field defaults of :class:`~mpemda_ros.cables.CableModel`. ``config/planner.yaml`` is
generated from the table (:func:`parameters_yaml`, ``scripts/generate_planner_yaml.py``)
and a test checks that the committed file is that output.

Validation (:func:`validate_settings`, :func:`check_change`) is plain Python; only the
descriptors are ROS messages (``rcl_interfaces``).
"""

import dataclasses
import math
import textwrap
from typing import Dict, List, Optional, Sequence, Tuple

from mpemda_ros import cables, resources
from mpemda_ros import scene as scene_mod
from mpemda_ros.node import core, execution
from mpemda_ros.problem import PlannerConfig
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
import yaml

NODE_NAME = 'mpemda_planner'
REPLAN_POLICIES = ('on_invalid', 'always')

_PLANNER_DEFAULTS = PlannerConfig()
_CABLE_DEFAULTS = cables.CableModel()


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """
    One parameter: its name, default, description and coarse descriptor ranges.

    The ranges go into the ParameterDescriptor (shown by ``ros2 param describe``, enforced
    by rclpy); the exact rules are in :func:`validate_settings`.
    """

    name: str
    default: object
    description: str
    float_range: Optional[Tuple[float, float]] = None
    int_range: Optional[Tuple[int, int]] = None


def _ros_value(value: object) -> object:
    """Return a default as a ROS parameter value: tuples become lists (arrays)."""
    return list(value) if isinstance(value, tuple) else value


def _planner(name: str) -> object:
    """Return the default of PlannerConfig field ``name`` (the parameter of that name)."""
    return _ros_value(_PLANNER_DEFAULTS.flat()[name])


def _cables(field: str) -> object:
    """Return the default of CableModel field ``field`` (parameter ``cables.<field>``)."""
    return _ros_value(getattr(_CABLE_DEFAULTS, field))


#: The node's parameters in declaration order.
PARAMETERS: Tuple[ParameterSpec, ...] = (
    ParameterSpec('variant', _planner('variant'), 'planner: ' + ' '.join(core.variant_names())),
    ParameterSpec('n', _planner('n'), 'virtual small links per link (real, >= 1), Eq. 10-14',
                  (1.0, 100.0)),
    ParameterSpec('n_sweep', _planner('n_sweep'),
                  '[start, stop, step] of the n grid that AUTO runs'),
    ParameterSpec('psi_max_deg', _planner('psi_max_deg'),
                  'design angle psi_max of the selection ranges (deg), below psi_limit_deg',
                  (0.0, 90.0)),
    ParameterSpec('psi_limit_deg', _planner('psi_limit_deg'),
                  'hard limit on every joint deflection psi_i (deg)', (0.0, 180.0)),
    ParameterSpec('link_length', _planner('link_length'), 'link length L (m), > 0',
                  (0.0, 1000.0)),
    ParameterSpec('num_links', _planner('num_links'), 'number of links N', None, (1, 1000)),
    ParameterSpec('clearance', _planner('clearance'),
                  'required minimum distance to the obstacles (m)', (0.0, 1000.0)),
    ParameterSpec('start', [0.0, 0.0, 0.0], 'start point [x, y, z] (m); the platform feeds '
                  'along +X; overrides the scene file'),
    ParameterSpec('straight_length', 7.0, 'straight run along +X before the planned part '
                  '(m); overrides the scene file', (0.0, 1000.0)),
    ParameterSpec('goal', [20.0, 0.0, 0.0], 'goal [x, y, z] (m) used before any goal_pose; '
                  'setting it replans to it'),
    ParameterSpec('scene_file', '', 'scene YAML (docs/scene_format.md); empty: the '
                  'installed config/paper_scene.yaml'),
    ParameterSpec('frame_id', 'world', 'planning frame; messages in another frame are '
                  'rejected (no tf2)'),
    ParameterSpec('replan_policy', REPLAN_POLICIES[0], 'on_invalid: replan on new obstacles '
                  'only when they make the path or the arm violate the clearance; always: on '
                  'every change'),
    ParameterSpec('use_goal_orientation', False, 'use the goal pose x axis as the approach '
                  'direction (ES2/VS2)'),
    ParameterSpec('aim_distance', _planner('aim_distance'),
                  'd_aim reading: squared (as printed) or euclidean'),
    ParameterSpec('refine', _planner('refine'),
                  'apply the J-optimal refinement to the planned path'),
    ParameterSpec('time_budget', _planner('time_budget'),
                  'seconds a plan may take: AUTO, COMPLETE and the fallback return the best '
                  'feasible path found within it, or fail within it plus 10 %', (0.0, 3600.0)),
    ParameterSpec('fallback', _planner('fallback'),
                  'when the configured variant finds no feasible path, go on with AUTO and '
                  'the COMPLETE stage inside the same time budget'),
    ParameterSpec('cloud.inflation', 0.1, 'radius added around every obstacle_cloud point '
                  '(m)', (0.0, 100.0)),
    ParameterSpec('cloud.voxel_size', 0.0, 'voxel size for downsampling obstacle_cloud (m); '
                  '0: off', (0.0, 100.0)),
    ParameterSpec('cloud.timeout', 2.0, 'seconds without an obstacle_cloud after which the '
                  'last cloud is reported stale (WARN, it is kept); 0: never', (0.0, 3600.0)),
    ParameterSpec('cables.per_link', _cables('per_link'), 'cables per link', None, (1, 64)),
    ParameterSpec('cables.radius', _cables('radius'),
                  'radius of the cable holes on the discs (m), > 0', (0.0, 100.0)),
    ParameterSpec('cables.disc_offset', _cables('disc_offset'),
                  'distance of the guide discs from the joint centre (m), > 0', (0.0, 100.0)),
    ParameterSpec('feed_speed', 0.5, 'platform feed speed (m/s) that times the motion, > 0',
                  (0.0, 1000.0)),
    ParameterSpec('setpoint_rate', 20.0, 'rate of joint_setpoints and cable_commands (Hz), '
                  '> 0', (0.0, 1000.0)),
    ParameterSpec('stream_setpoints', True, 'stream joint_setpoints and cable_commands'),
    ParameterSpec('execution.feedback_topic', '', 'sensor_msgs/JointState topic whose '
                  'base_feed joint gives where the arm is (closed loop); empty: open loop, '
                  'the arm is where the stream put it'),
    ParameterSpec('execution.feedback_timeout', 0.5, 'seconds without feedback after which '
                  'the arm is held (closed loop), > 0', (0.0, 3600.0)),
    ParameterSpec('execution.auto_start', True, 'a plan accepted while the arm rests (idle, '
                  'done) starts moving by itself; false: on ~/resume'),
    ParameterSpec('execution.on_blocked', execution.ON_BLOCKED[0], 'hold: a blocked arm '
                  'holds; retract: an obstacle that reaches the body makes the arm retract '
                  'along the path, and a plan may continue behind the tip'),
    ParameterSpec('execution.margin', 0.5, 'seconds added to time_budget in the stopping '
                  'distance feed_speed * (time_budget + margin): the motion the guard checks '
                  'ahead and the prefix a replan keeps (>= 0)', (0.0, 3600.0)),
)
NAMES: Tuple[str, ...] = tuple(spec.name for spec in PARAMETERS)
DEFAULTS: Dict[str, object] = {spec.name: spec.default for spec in PARAMETERS}
_SPECS: Dict[str, ParameterSpec] = {spec.name: spec for spec in PARAMETERS}


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """Return the ParameterDescriptor of one parameter (description and ranges)."""
    msg = ParameterDescriptor(name=spec.name, description=spec.description, read_only=False)
    if spec.float_range is not None:
        low, high = spec.float_range
        msg.floating_point_range = [FloatingPointRange(from_value=float(low),
                                                       to_value=float(high), step=0.0)]
    if spec.int_range is not None:
        low, high = spec.int_range
        msg.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=1)]
    return msg


def declare(node: object) -> Dict[str, object]:
    """
    Declare every parameter on ``node`` (an rclpy Node); return the resulting values.

    The values are the defaults unless overridden (``--ros-args -p``, a params file).
    """
    for spec in PARAMETERS:
        node.declare_parameter(spec.name, spec.default, descriptor(spec))
    return {name: node.get_parameter(name).value for name in NAMES}


def coerced(name: str, value: object) -> Optional[object]:
    """
    Return ``value`` as the type of parameter ``name`` when only a cast differs, else None.

    A whole number for a double parameter (``-p n:=2``) becomes that double, a list of whole
    numbers for a double array (``-p goal:=[20,0,0]``) that list of doubles. Anything else
    (another parameter, a right type, a bool, a fraction for an integer) returns None and is
    left to the type check.
    """
    spec = _SPECS.get(name)
    if spec is None:
        return None
    default = spec.default
    if isinstance(default, float) and _whole(value):
        return float(value)
    if isinstance(default, list) and default and isinstance(default[0], float) and \
            isinstance(value, (list, tuple)) and value and all(_whole(v) for v in value):
        return [float(v) for v in value]
    return None


def _whole(value: object) -> bool:
    """Return whether ``value`` is an integer (not a bool, which is an int in Python)."""
    return isinstance(value, int) and not isinstance(value, bool)


def type_name(spec: ParameterSpec) -> str:
    """Return the ROS type of a parameter as docs/interface.md writes it (``double[3]``)."""
    names = {bool: 'bool', int: 'int', float: 'double', str: 'string'}
    if isinstance(spec.default, list):
        return '%s[%d]' % (names[type(spec.default[0])], len(spec.default))
    return names[type(spec.default)]


def help_text(program: str) -> str:
    """Return the text of ``planner --help``: usage and every parameter of the table."""
    lines = ['usage: %s [--ros-args -p NAME:=VALUE ... | --params-file FILE]' % program, '',
             'The MPE-MDA planner node %s (docs/interface.md). Parameters:' % NODE_NAME, '']
    for spec in PARAMETERS:
        # As YAML (the params file's spelling), in a one-element list to keep one line.
        default = yaml.safe_dump([spec.default], default_flow_style=True).strip()[1:-1]
        lines.append('  %s (%s, default %s)' % (spec.name, type_name(spec), default))
        lines.extend('      ' + line for line in textwrap.wrap(spec.description, 80))
    return '\n'.join(lines) + '\n'


def _finite_vector(value: object, length: int) -> Optional[Tuple[float, ...]]:
    try:
        vector = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        return None
    if len(vector) != length or not all(math.isfinite(v) for v in vector):
        return None
    return vector


def planner_config(settings: Dict[str, object]) -> PlannerConfig:
    """Return the PlannerConfig of a full set of parameter values."""
    return PlannerConfig.from_flat(
        variant=str(settings['variant']), n=float(settings['n']),
        n_sweep=tuple(float(v) for v in settings['n_sweep']),
        psi_max_deg=float(settings['psi_max_deg']),
        psi_limit_deg=float(settings['psi_limit_deg']),
        link_length=float(settings['link_length']), num_links=int(settings['num_links']),
        clearance=float(settings['clearance']), aim_distance=str(settings['aim_distance']),
        refine=bool(settings['refine']), time_budget=float(settings['time_budget']),
        fallback=bool(settings['fallback']),
        # The whole-body clearance is not part of what the path claims: computed once the
        # path is out (planning.Pipeline), ~2.5 ms off the replanning latency.
        body_clearance=False)


def cable_model(settings: Dict[str, object]) -> cables.CableModel:
    """Return the CableModel of a full set of parameter values."""
    return cables.CableModel(per_link=int(settings['cables.per_link']),
                             radius=float(settings['cables.radius']),
                             disc_offset=float(settings['cables.disc_offset']))


def execution_config(settings: Dict[str, object]) -> execution.ExecutionConfig:
    """Return the ExecutionConfig of a full set of parameter values."""
    speed = float(settings['feed_speed'])
    return execution.ExecutionConfig(
        feed_speed=speed, setpoint_rate=float(settings['setpoint_rate']),
        stopping=execution.stopping_distance(speed, float(settings['time_budget']),
                                             float(settings['execution.margin'])),
        auto_start=bool(settings['execution.auto_start']),
        on_blocked=str(settings['execution.on_blocked']),
        closed_loop=bool(str(settings['execution.feedback_topic'])),
        feedback_timeout=float(settings['execution.feedback_timeout']),
        start_x=float(settings['start'][0]),
        arm_length=int(settings['num_links']) * float(settings['link_length']))


def validate_settings(settings: Dict[str, object]) -> Optional[str]:
    """
    Return None when a full set of parameter values is valid, else the reason.

    The whole resulting configuration is checked (e.g. psi_max_deg against the current
    psi_limit_deg), through :meth:`PlannerConfig.validate` plus the node's own parameters.
    """
    for name in ('start', 'goal', 'n_sweep'):
        if _finite_vector(settings[name], 3) is None:
            return '%s must be 3 finite numbers, got %r' % (name, list(settings[name]))
    for name in ('n', 'time_budget', 'psi_max_deg', 'psi_limit_deg', 'link_length', 'clearance',
                 'straight_length', 'cloud.inflation', 'cloud.voxel_size', 'cloud.timeout',
                 'cables.radius', 'cables.disc_offset', 'feed_speed', 'setpoint_rate',
                 'execution.feedback_timeout', 'execution.margin'):
        if not math.isfinite(float(settings[name])):
            return '%s must be finite, got %r' % (name, settings[name])
    reason = core.unknown_variant(str(settings['variant'])) or \
        planner_config(settings).validate()
    if reason:
        return reason
    for name in ('cables.radius', 'cables.disc_offset', 'feed_speed', 'setpoint_rate',
                 'execution.feedback_timeout'):
        if float(settings[name]) <= 0.0:
            return '%s must be positive, got %g' % (name, settings[name])
    for name in ('straight_length', 'cloud.inflation', 'cloud.voxel_size', 'cloud.timeout',
                 'execution.margin'):
        if float(settings[name]) < 0.0:
            return '%s must be >= 0, got %g' % (name, settings[name])
    if int(settings['cables.per_link']) < 1:
        return 'cables.per_link must be >= 1, got %d' % settings['cables.per_link']
    if settings['replan_policy'] not in REPLAN_POLICIES:
        return 'replan_policy must be on_invalid or always, got %r' % (
            settings['replan_policy'],)
    if not str(settings['frame_id']):
        return 'frame_id must not be empty'
    if settings['execution.on_blocked'] not in execution.ON_BLOCKED:
        return 'execution.on_blocked must be hold or retract, got %r' % (
            settings['execution.on_blocked'],)
    return None


def load_base_scene(scene_file: str) -> scene_mod.Scene:
    """Load ``scene_file`` or, when it is empty, the installed paper scene."""
    return scene_mod.load_scene(scene_file or resources.default_scene_path())


@dataclasses.dataclass(frozen=True)
class ParameterChange:
    """
    A validated parameter change, ready to apply.

    Attributes
    ----------
    settings : dict
        The full set of parameter values after the change.
    names : frozenset of str
        The parameters the request set (a goal set to its current value still counts).
    base_scene : Scene or None
        The scene of ``scene_file`` when the request set it (loaded to validate it).

    """

    settings: Dict[str, object]
    names: frozenset
    base_scene: Optional[scene_mod.Scene] = None


def check_change(settings: Dict[str, object], changes: Sequence[Tuple[str, object]]
                 ) -> Tuple[Optional[ParameterChange], str, bool]:
    """
    Validate setting ``changes`` (name, value) on top of the full ``settings``.

    Returns ``(change, '', False)`` when valid, else ``(None, reason, True)`` (the node logs
    the refusal). Names outside the table (``use_sim_time``, ``qos_overrides.*``: rclpy owns
    them) are not the planner's: they are left out of the change, whose ``names`` is empty
    when the request sets only such parameters. Setting ``scene_file`` (even to the same
    value) loads the file: a file that is missing or invalid now is refused.
    """
    new = dict(settings)
    ours = [(name, value) for name, value in changes if name in DEFAULTS]
    for name, value in ours:
        new[name] = value
    if not ours:
        # Only parameters that other parts of the node own (use_sim_time, qos_overrides.*):
        # rclpy handles them; nothing of the planner changes.
        return ParameterChange(settings=new, names=frozenset()), '', False
    try:
        reason = validate_settings(new)
    except (TypeError, ValueError) as error:
        reason = str(error)
    names = frozenset(name for name, _ in ours)
    base_scene = None
    if reason is None and 'scene_file' in names:
        try:
            base_scene = load_base_scene(str(new['scene_file']))
        except (OSError, ValueError) as error:
            reason = 'cannot load scene_file %r: %s' % (new['scene_file'], error)
    if reason:
        return None, reason, True
    return ParameterChange(settings=new, names=names, base_scene=base_scene), '', False


#: Header of the generated config/planner.yaml.
YAML_HEADER = """\
# ROS parameters of the mpemda_planner node with their defaults (docs/interface.md).
# Generated from mpemda_ros/node/parameters.py by scripts/generate_planner_yaml.py: edit the
# table there, not this file (test/test_parameters.py checks that they agree).
# Use: ros2 run mpemda_ros planner --ros-args --params-file config/planner.yaml
# The key /** (every node name and namespace) also reaches a renamed or namespaced node.
"""


def parameters_yaml() -> str:
    """Return the text of config/planner.yaml: every parameter with its default."""
    lines: List[str] = [YAML_HEADER.rstrip('\n'), '/**:', '  ros__parameters:']
    for spec in PARAMETERS:
        lines.extend('    # ' + line for line in textwrap.wrap(spec.description, 93))
        # Arrays in flow style ([x, y, z]), scalars plain.
        flow = None if isinstance(spec.default, list) else False
        lines.append('    ' + yaml.safe_dump({spec.name: spec.default}, sort_keys=False,
                                             default_flow_style=flow).strip())
    return '\n'.join(lines) + '\n'
