"""The node's parameter table: one source for the defaults, the yaml file and validation."""

import os

from mpemda_ros import cables, resources
from mpemda_ros.node import core, parameters
from mpemda_ros.problem import PlannerConfig
import pytest
import rclpy
from rclpy.node import Node
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PLANNER_YAML = os.path.join(ROOT, 'config', 'planner.yaml')


def _yaml_parameters(text):
    """Return the ros__parameters of the /** key of a params file's text."""
    data = yaml.safe_load(text)
    assert list(data) == ['/**'], 'the wildcard key reaches any node name and namespace'
    return data['/**']['ros__parameters']


def test_committed_yaml_is_the_generated_one():
    with open(PLANNER_YAML) as fh:
        committed = fh.read()
    assert committed == parameters.parameters_yaml(), (
        'config/planner.yaml is out of date: run scripts/generate_planner_yaml.py')


def test_yaml_holds_every_parameter_with_its_default_and_type():
    with open(PLANNER_YAML) as fh:
        values = _yaml_parameters(fh.read())
    assert list(values) == list(parameters.NAMES)
    for spec in parameters.PARAMETERS:
        value = values[spec.name]
        # A double parameter given as 1 in yaml would be refused as an integer.
        assert value == spec.default and type(value) is type(spec.default), spec.name
        if isinstance(value, list):
            assert [type(v) for v in value] == [type(v) for v in spec.default], spec.name


def test_planner_defaults_are_plannerconfig_fields():
    """Every parameter named like a PlannerConfig field has that field's default."""
    flat = PlannerConfig().flat()
    shared = set(flat) & set(parameters.NAMES)
    assert shared == {'variant', 'n', 'n_sweep', 'psi_max_deg', 'psi_limit_deg',
                      'link_length', 'num_links', 'clearance', 'aim_distance', 'refine',
                      'time_budget', 'fallback'}
    for name in shared:
        default = flat[name]
        expected = list(default) if isinstance(default, tuple) else default
        assert parameters.DEFAULTS[name] == expected, name
    # Round trip: the node's default configuration is the library's, but for the
    # whole-body clearance that the node computes after publishing the path.
    assert parameters.planner_config(parameters.DEFAULTS) == PlannerConfig(
        body_clearance=False)


def test_cable_defaults_are_cablemodel_fields():
    assert parameters.cable_model(parameters.DEFAULTS) == cables.CableModel()


def test_defaults_are_valid_and_describe_the_variants():
    assert parameters.validate_settings(dict(parameters.DEFAULTS)) is None
    variant = next(s for s in parameters.PARAMETERS if s.name == 'variant')
    assert variant.description.split()[1:] == list(core.variant_names())
    for spec in parameters.PARAMETERS:
        msg = parameters.descriptor(spec)
        assert msg.name == spec.name and msg.description == spec.description
        if spec.float_range is not None:
            low, high = spec.float_range
            assert low <= spec.default <= high, spec.name
            assert (msg.floating_point_range[0].from_value,
                    msg.floating_point_range[0].to_value) == (low, high)
        if spec.int_range is not None:
            low, high = spec.int_range
            assert low <= spec.default <= high, spec.name
            assert msg.integer_range[0].from_value == low
            assert msg.integer_range[0].to_value == high


@pytest.mark.parametrize('changes, text, logged', [
    ([('psi_max_deg', 43.0)], 'psi_max_deg (43) must be below psi_limit_deg', True),
    ([('goal', [1.0, 2.0])], 'goal must be 3 finite numbers', True),
    ([('feed_speed', 0.0)], 'feed_speed must be positive', True),
    ([('replan_policy', 'never')], 'replan_policy must be on_invalid or always', True),
    ([('scene_file', '/nonexistent/scene.yaml')], "cannot load scene_file '/nonexistent", True),
])
def test_check_change_refuses_with_the_reason(changes, text, logged):
    settings = dict(parameters.DEFAULTS)
    change, reason, was_logged = parameters.check_change(settings, changes)
    assert change is None and text in reason and was_logged == logged
    assert settings == parameters.DEFAULTS, 'the current settings are not modified'


def test_check_change_leaves_other_parameters_to_rclpy():
    """use_sim_time and qos_overrides.* are not the planner's: an empty change, no refusal."""
    settings = dict(parameters.DEFAULTS)
    change, reason, _ = parameters.check_change(
        settings, [('use_sim_time', True), ('qos_overrides./goal_pose.subscription.depth', 3)])
    assert reason == '' and change.names == frozenset() and change.settings == settings
    change, _, _ = parameters.check_change(settings, [('use_sim_time', True), ('n', 1.2)])
    assert change.names == {'n'} and change.settings == dict(settings, n=1.2)


@pytest.mark.parametrize('name, value, expected', [
    ('n', 2, 2.0), ('goal', [20, 1, 0], [20.0, 1.0, 0.0]), ('n_sweep', [1, 3, 1], [1.0, 3.0, 1.0]),
    ('n', 2.5, None), ('n', True, None), ('num_links', 8, None), ('num_links', 8.0, None),
    ('goal', [20, 1.5, 0], None), ('use_sim_time', 1, None), ('variant', 3, None)])
def test_whole_numbers_are_coerced_for_doubles_only(name, value, expected):
    coerced = parameters.coerced(name, value)
    assert coerced == expected
    if expected is not None:
        assert type(coerced) is type(parameters.DEFAULTS[name])
        if isinstance(coerced, list):
            assert all(type(v) is float for v in coerced)


def test_help_text_lists_every_parameter_with_type_default_and_description():
    text = parameters.help_text('planner')
    for spec in parameters.PARAMETERS:
        line = next(line for line in text.splitlines()
                    if line.startswith('  %s (' % spec.name))
        kind, default = line.split('(', 1)[1].rstrip(')').split(', default ')
        assert kind == parameters.type_name(spec)
        assert yaml.safe_load(default) == spec.default, spec.name   # round trip
        assert ' '.join(spec.description.split()) in ' '.join(text.split())


def test_check_change_merges_and_loads_the_scene_file():
    settings = dict(parameters.DEFAULTS)
    change, reason, _ = parameters.check_change(settings, [('n', 1.2), ('psi_limit_deg', 45.0),
                                                           ('psi_max_deg', 44.0)])
    assert reason == '' and change.base_scene is None
    assert change.settings == dict(settings, n=1.2, psi_limit_deg=45.0, psi_max_deg=44.0)
    assert change.names == {'n', 'psi_limit_deg', 'psi_max_deg'}
    # The whole change is validated: the same psi_max_deg alone is refused.
    assert parameters.check_change(settings, [('psi_max_deg', 44.0)])[0] is None
    # Setting scene_file (even to its current value) loads it.
    change, _, _ = parameters.check_change(settings, [('scene_file', '')])
    paper = parameters.load_base_scene(resources.default_scene_path())
    assert len(change.base_scene.obstacles) == len(paper.obstacles) == 5


@pytest.mark.parametrize('name, namespace', [('mpemda_planner', '/robot1'),
                                             ('renamed_planner', '/')])
def test_params_file_reaches_a_namespaced_or_renamed_node(tmp_path, name, namespace):
    """The /** key applies to any node: a namespaced or renamed planner gets the file."""
    values = dict(parameters.DEFAULTS, n=1.7, frame_id='map', num_links=6)
    text = parameters.parameters_yaml()
    for key, value in (('n', 1.7), ('frame_id', 'map'), ('num_links', 6)):
        old = yaml.safe_dump({key: parameters.DEFAULTS[key]}).strip()
        assert ('    %s\n' % old) in text
        text = text.replace('    %s\n' % old, '    %s\n' % yaml.safe_dump({key: value}).strip())
    path = tmp_path / 'planner.yaml'
    path.write_text(text)
    context = rclpy.Context()
    rclpy.init(context=context, args=['--ros-args', '--params-file', str(path)])
    node = None
    try:
        node = Node(name, namespace=namespace, context=context)
        assert parameters.declare(node) == values
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
