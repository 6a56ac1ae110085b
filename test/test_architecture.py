"""Pure core, thin shell: only the node's shell and conversions.py may import ROS."""

import ast
import os

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                       'mpemda_ros')
ROS_MODULES = ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'std_msgs', 'std_srvs',
               'geometry_msgs', 'nav_msgs', 'sensor_msgs', 'trajectory_msgs',
               'visualization_msgs', 'diagnostic_msgs', 'shape_msgs')
#: Module (relative path) -> the ROS packages it may import.
SHELL = {'conversions.py': ROS_MODULES, os.path.join('node', 'shell.py'): ROS_MODULES,
         # The parameter descriptors are rcl_interfaces messages.
         os.path.join('node', 'parameters.py'): ('rcl_interfaces',)}


def imported_modules(path):
    tree = ast.parse(open(path).read(), path)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name
        elif isinstance(node, ast.ImportFrom) and node.module:
            yield node.module
            for alias in node.names:   # from package import module
                yield '%s.%s' % (node.module, alias.name)


def package_modules():
    for folder, _, files in os.walk(PACKAGE):
        for name in files:
            if name.endswith('.py'):
                yield os.path.relpath(os.path.join(folder, name), PACKAGE)


def test_core_modules_never_import_ros():
    offenders = []
    for relative in package_modules():
        allowed = SHELL.get(relative, ())
        for module in imported_modules(os.path.join(PACKAGE, relative)):
            top = module.split('.')[0]
            if top in ROS_MODULES and top not in allowed:
                offenders.append('%s imports %s' % (relative, module))
    assert not offenders, offenders


def test_the_check_sees_the_shell():
    """The check would fail on the shell modules: it can catch a violation."""
    modules = set(imported_modules(os.path.join(PACKAGE, 'node', 'shell.py')))
    assert any(m.split('.')[0] == 'rclpy' for m in modules)


def test_the_node_calls_the_planners_through_one_module():
    """Only node/core.py imports the planning entry point (one line to move it)."""
    importers = sorted(
        relative for relative in package_modules()
        if relative.startswith('node' + os.sep) and any(
            m == 'mpemda_ros.planners' or m.startswith('mpemda_ros.planners.')
            for m in imported_modules(os.path.join(PACKAGE, relative))))
    assert importers == [os.path.join('node', 'core.py')]
