"""
The layers of mpemda_ros: every module placed, imports only downward, ROS only in the shell.

The checks parse the sources (ast), function-level imports included, so they hold whether
or not a code path runs; each check is also shown to fail on a constructed violation.
"""

import ast
import fnmatch
import os

import pytest

# The layer table of mpemda_ros (docs/architecture.md describes it; this is its one source).
# A module may import modules of its own layer or of lower layers only. Every module of the
# package must match one pattern here (dotted names inside the package; ``*`` also matches
# subpackages): a new module fails test_every_module_is_placed until it is placed.
LAYERS = (
    ('geometry and kinematics', ('__init__', 'kernels', 'scene', 'scene_families',
                                 'potential', 'selection', 'follow', 'cables', 'resources',
                                 'urdf')),
    ('problem types', ('problem',)),
    ('path sweep and evaluation', ('sweep', 'evaluation', 'bounds', 'invariants')),
    ('planners', ('planners', 'planners.*', 'refine')),
    ('pipeline', ('pipeline',)),
    ('shell', ('cli', 'plotting', 'conversions', 'node', 'node.*')),
)
ROS_MODULES = ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'std_srvs',
               'geometry_msgs', 'nav_msgs', 'sensor_msgs', 'trajectory_msgs',
               'visualization_msgs', 'diagnostic_msgs', 'shape_msgs', 'lifecycle_msgs')
# Of the shell, only these talk to ROS, each to the packages listed: the message conversion,
# the rclpy shell of the node, the managed (lifecycle) variant of that shell (it subclasses
# rclpy.lifecycle.LifecycleNode) and its parameter table (descriptors are rcl_interfaces
# messages). The node's other parts (inputs, planning, worker) are plain Python.
ROS_SHELL = {'conversions': ROS_MODULES, 'node.shell': ROS_MODULES,
             'node.managed': ('rclpy', 'lifecycle_msgs'), 'node.parameters': ('rcl_interfaces',)}
# The node reaches the planning core through this one module only.
NODE_DOOR = 'node.core'
# The only imports inside functions: (module, imported module), each for start-up time or an
# optional dependency, and said so by a comment starting '# Imported here' at most three lines
# above it. Never to dodge an import cycle (the layers have none).
FUNCTION_LEVEL_IMPORTS = {
    ('plotting', 'matplotlib'), ('plotting', 'matplotlib.pyplot'),
    ('refine', 'matplotlib'), ('refine', 'matplotlib.pyplot'),
    ('resources', 'ament_index_python.packages'),
    ('cables', 'scipy.optimize'), ('refine', 'scipy.optimize'), ('scene', 'scipy.spatial'),
    ('kernels', 'numba'), ('kernels', 'logging'), ('kernels', 'tempfile'),
    ('kernels', 'subprocess'),
}

PACKAGE_NAME = 'mpemda_ros'
PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                       PACKAGE_NAME)


def package_sources(root=PACKAGE):
    """Return {dotted module name inside the package: (source, is_package)}."""
    sources = {}
    for folder, _, files in os.walk(root):
        for name in sorted(files):
            if not name.endswith('.py'):
                continue
            relative = os.path.relpath(os.path.join(folder, name), root)[:-3]
            parts = relative.split(os.sep)
            is_package = parts[-1] == '__init__'
            if is_package and len(parts) > 1:
                parts = parts[:-1]
            with open(os.path.join(folder, name)) as handle:
                sources['.'.join(parts)] = (handle.read(), is_package)
    return sources


def layer_of(module):
    """Return the index of the module's layer in LAYERS, or None when it is not placed."""
    for index, (_, patterns) in enumerate(LAYERS):
        if any(fnmatch.fnmatchcase(module, pattern) for pattern in patterns):
            return index
    return None


def _ros_allowed(module, shell=ROS_SHELL):
    """Return the ROS packages that ``module`` may import (none outside the ROS shell)."""
    return shell.get(module, ())


def imports_of(module, source, is_package, known):
    """
    Yield (imported module, line, function_level) for every import in a module's source.

    Names inside the package come back relative to it ('scene', 'planners.apf', '__init__'
    for the package itself); others absolute ('numpy'). ``from a import b`` gives ``a.b``
    when that is a module of the package, else ``a``; relative imports are resolved.
    """
    tree = ast.parse(source, module)
    package = module.split('.') if is_package else module.split('.')[:-1]
    if module == '__init__':
        package = []

    def internal(dotted):
        if dotted == PACKAGE_NAME:
            return '__init__'
        if dotted.startswith(PACKAGE_NAME + '.'):
            return dotted[len(PACKAGE_NAME) + 1:]
        return dotted

    def visit(node, nested):
        for child in ast.iter_child_nodes(node):
            inner = nested or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                 ast.Lambda, ast.ClassDef))
            if isinstance(child, ast.Import):
                for alias in child.names:
                    yield internal(alias.name), child.lineno, nested
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package[:len(package) - child.level + 1]
                    parent = '.'.join([PACKAGE_NAME] + base +
                                      ([child.module] if child.module else []))
                else:
                    parent = child.module
                for alias in child.names:
                    candidate = internal(parent + '.' + alias.name)
                    yield (candidate if candidate in known else internal(parent),
                           child.lineno, nested)
            yield from visit(child, inner)

    yield from visit(tree, False)


def layer_violations(sources):
    """Return the unplaced modules and the imports of a higher layer, as messages."""
    known = set(sources)
    found = []
    for module, (source, is_package) in sorted(sources.items()):
        own = layer_of(module)
        if own is None:
            found.append('%s is in no layer of LAYERS' % module)
            continue
        for imported, line, _ in imports_of(module, source, is_package, known):
            if imported not in known:
                continue
            theirs = layer_of(imported)
            if theirs is None or theirs > own:
                found.append('%s:%d (%s) imports %s (%s)' % (
                    module, line, LAYERS[own][0], imported,
                    'no layer' if theirs is None else LAYERS[theirs][0]))
    return found


def ros_violations(sources, shell=ROS_SHELL):
    """Return the imports of ROS outside the ROS shell (or beyond its packages), as messages."""
    known = set(sources)
    found = []
    for module, (source, is_package) in sorted(sources.items()):
        allowed = _ros_allowed(module, shell)
        for imported, line, _ in imports_of(module, source, is_package, known):
            top = imported.split('.')[0]
            if top in ROS_MODULES and top not in allowed:
                found.append('%s:%d imports %s' % (module, line, imported))
    return found


def core_importers(sources):
    """Return the node modules that import the planning core (planners, pipeline)."""
    known = set(sources)
    return sorted(
        module for module, (source, is_package) in sources.items()
        if fnmatch.fnmatchcase(module, 'node.*') and any(
            imported == 'pipeline' or imported.split('.')[0] == 'planners'
            for imported, _, _ in imports_of(module, source, is_package, known)))


def function_import_violations(sources, allowed=FUNCTION_LEVEL_IMPORTS):
    """Return the function-level imports not allowed or not commented, and stale entries."""
    known = set(sources)
    found, seen = [], set()
    for module, (source, is_package) in sorted(sources.items()):
        lines = source.splitlines()
        for imported, line, nested in imports_of(module, source, is_package, known):
            if not nested:
                continue
            seen.add((module, imported))
            if (module, imported) not in allowed:
                found.append('%s:%d imports %s inside a function' % (module, line, imported))
            elif not any(text.strip().startswith('# Imported here')
                         for text in lines[max(0, line - 4):line]):
                found.append("%s:%d imports %s inside a function without a '# Imported "
                             "here' comment saying why" % (module, line, imported))
    found += ['%s no longer imports %s inside a function: remove it from the allowlist' % entry
              for entry in sorted(set(allowed) - seen)]
    return found


@pytest.fixture(scope='module')
def sources():
    return package_sources()


def test_every_module_is_placed_and_imports_only_downward(sources):
    assert {'scene', 'problem', 'evaluation', 'planners', 'planners.registry', 'pipeline',
            'cli', 'node'} <= set(sources)
    assert layer_violations(sources) == []


def test_only_the_ros_shell_imports_ros(sources):
    assert ros_violations(sources) == []


def test_the_node_calls_the_planning_core_through_one_module(sources):
    """Only node/core.py imports the pipeline or the planners (one line to move them)."""
    assert core_importers(sources) == [NODE_DOOR]


def test_function_level_imports_are_exactly_the_allowed_ones(sources):
    assert function_import_violations(sources) == []


def _synthetic(**modules):
    return {name: (source, name in ('__init__', 'planners')) for name, source in
            modules.items()}


def test_the_layer_check_can_fail():
    """An upward import, an unplaced module and a relative upward import are all caught."""
    fine = _synthetic(scene='import numpy\n', problem='from mpemda_ros import scene\n',
                      planners='from . import registry\n',
                      **{'planners.registry': 'from mpemda_ros.problem import X\n'},
                      pipeline='from mpemda_ros.planners import registry\n')
    assert layer_violations(fine) == []
    upward = dict(fine, scene=('from mpemda_ros.pipeline import plan\n', False))
    assert layer_violations(upward) == ['scene:1 (geometry and kinematics) imports pipeline '
                                        '(pipeline)']
    relative = dict(fine, **{'planners.registry': ('def f():\n    from ..pipeline import p\n',
                                                   False)})
    assert layer_violations(relative) == ['planners.registry:2 (planners) imports pipeline '
                                          '(pipeline)']
    unplaced = dict(fine, stray=('import numpy\n', False))
    assert layer_violations(unplaced) == ['stray is in no layer of LAYERS']


def test_the_ros_check_can_fail(sources):
    core = _synthetic(pipeline='import numpy\nfrom rclpy.node import Node\n')
    assert ros_violations(core) == ['pipeline:2 imports rclpy.node']
    assert ros_violations(_synthetic(**{'node.shell': 'import rclpy\n'})) == []
    assert ros_violations(_synthetic(**{'node.parameters': 'import rclpy\n'})) == [
        'node.parameters:1 imports rclpy']
    assert ros_violations(_synthetic(**{'node.planning': 'import rclpy\n'})) == [
        'node.planning:1 imports rclpy']
    # And on the real shell: the check sees its ROS imports once the shell is not exempt.
    node = {'pipeline': sources['node.shell']}
    assert any('rclpy' in found for found in ros_violations(node))
    assert core_importers(dict(sources, **{'node.worker': (
        'from mpemda_ros.pipeline import plan\n', False)})) == [NODE_DOOR, 'node.worker']


def test_the_function_import_check_can_fail():
    commented = ('def plot():\n    # Imported here for start-up time.\n'
                 '    import matplotlib\n')
    allowed = {('plotting', 'matplotlib')}
    assert function_import_violations(_synthetic(plotting=commented), allowed) == []
    bare = 'def plot():\n    import matplotlib\n'
    assert function_import_violations(_synthetic(plotting=bare), allowed) == [
        "plotting:2 imports matplotlib inside a function without a '# Imported here' "
        'comment saying why']
    dodge = 'def plan():\n    from mpemda_ros.pipeline import plan\n'
    assert function_import_violations(_synthetic(plotting=commented, refine=dodge),
                                      allowed) == [
        'refine:2 imports pipeline inside a function']
    assert function_import_violations(_synthetic(plotting='import matplotlib\n'), allowed) == [
        'plotting no longer imports matplotlib inside a function: remove it from the '
        'allowlist']
