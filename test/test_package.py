"""The ament_python package layout: package.xml, setup files, installed data and launcher."""

import ast
import configparser
import importlib.metadata
import importlib.util
import os
import stat
import subprocess
import sys
import xml.etree.ElementTree as ElementTree

import pytest
import ros_helpers
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: Where the package is installed: its ament index prefix (colcon's install space under
#: colcon test), else this interpreter's environment (the venv of scripts/bootstrap.sh).
PREFIX = ros_helpers.package_prefix() or sys.prefix
SHARE = os.path.join(PREFIX, 'share', 'mpemda_ros')


#: rosdep keys of the imported distributions whose key is not the module's name.
ROSDEP_KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
               'threadpoolctl': 'python3-threadpoolctl', 'matplotlib': 'python3-matplotlib',
               'pytest': 'python3-pytest', 'hypothesis': 'python3-hypothesis',
               'psutil': 'python3-psutil', 'numba': 'python3-numba'}
#: Imported but not a dependency: this repository's own modules, and pytransform3d (no
#: rosdep key; setup.py's 'test' extra, test_urdf skips without it).
NOT_DEPENDENCIES = {'mpemda_ros', 'pytransform3d'}


def _imported_top_modules(paths):
    """Return the top-level names of every import (any depth) in the Python files."""
    names = set()
    for path in paths:
        with open(path, encoding='utf-8') as handle:
            tree = ast.parse(handle.read(), path)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(alias.name.split('.')[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and not node.level:
                names.add(node.module.split('.')[0])
    return names


def _python_files(*folders):
    return [os.path.join(folder, name) for top in folders
            for folder, _, files in os.walk(os.path.join(ROOT, top))
            for name in sorted(files) if name.endswith('.py')]


def _third_party(paths, local):
    """Return the rosdep keys of the non-stdlib, non-local imports of ``paths``."""
    return {ROSDEP_KEYS.get(name, name) for name in _imported_top_modules(paths)
            if name not in sys.stdlib_module_names and name not in local
            and name not in NOT_DEPENDENCIES}


def test_package_xml_is_format_3_ament_python_with_the_dependencies():
    """Every import of the package, launch file and tests is a declared dependency."""
    root = ElementTree.parse(os.path.join(ROOT, 'package.xml')).getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == 'mpemda_ros'
    assert root.find('export').findtext('build_type') == 'ament_python'
    exec_depends = {e.text for e in root.findall('exec_depend')}
    test_depends = {e.text for e in root.findall('test_depend')}
    run = _third_party(_python_files('mpemda_ros', 'launch'), set())
    assert run >= {'rclpy', 'python3-numpy', 'python3-scipy', 'launch_ros'}   # the scan works
    assert run - exec_depends == set()
    # The tests also import their helpers and bench/soak.py (test_reliability).
    local = {os.path.basename(p)[:-3] for p in _python_files('test', 'bench')}
    tests = _third_party(_python_files('test') + [os.path.join(ROOT, 'bench', 'soak.py')],
                         local)
    assert 'python3-pytest' in tests and 'python3-psutil' in tests
    assert tests - exec_depends - test_depends == set()
    assert {'python3-pytest', 'python3-flake8', 'python3-pydocstyle', 'ament_flake8',
            'ament_pep257'} <= test_depends


def test_setup_cfg_sends_scripts_to_lib_for_ros2_run():
    config = configparser.RawConfigParser()
    config.read(os.path.join(ROOT, 'setup.cfg'))
    assert config.get('develop', 'script_dir') == '$base/lib/mpemda_ros'
    assert config.get('install', 'install_scripts') == '$base/lib/mpemda_ros'
    assert os.path.isfile(os.path.join(ROOT, 'resource', 'mpemda_ros'))


def test_setup_py_keeps_ros_wheels_out_of_install_requires():
    text = open(os.path.join(ROOT, 'setup.py')).read()
    requires = text[text.index('install_requires'):text.index(']', text.index(
        'install_requires'))]
    assert 'ros' not in requires.lower() and 'rclpy' not in requires
    assert "'planner = mpemda_ros.node:main'" in text
    assert "'mpemda-plan = mpemda_ros.cli:main'" in text


@pytest.mark.skipif(not os.path.isdir(SHARE), reason='package not installed into this '
                    'environment (scripts/bootstrap.sh installs it)')
def test_installed_data_files_and_launcher():
    """A regular install puts share/, the ament index marker and lib/mpemda_ros/planner."""
    for relative in ('package.xml', 'config/paper_scene.yaml', 'config/planner.yaml',
                     'launch/planner.launch.py'):
        assert os.path.isfile(os.path.join(SHARE, relative)), relative
    marker = os.path.join(PREFIX, 'share', 'ament_index', 'resource_index', 'packages',
                          'mpemda_ros')
    assert os.path.isfile(marker)
    launcher = os.path.join(PREFIX, 'lib', 'mpemda_ros', 'planner')
    assert os.stat(launcher).st_mode & stat.S_IXUSR
    # The launcher that `ros2 run` starts: scripts/planner (pip: the node module with the
    # venv's python), or, from colcon's setup.py install, whose install_scripts goes to the
    # same folder, the console script of the ``planner`` entry point.
    with open(launcher) as fh:
        text = fh.read()
    with open(os.path.join(ROOT, 'scripts', 'planner')) as fh:
        ours = fh.read()
    assert '-m mpemda_ros.node' in ours and '../../bin/python3' in ours
    assert text == ours or "'console_scripts', 'planner'" in text, text[:300]


def test_entry_point_and_module_run_the_node_package_main():
    """``planner = mpemda_ros.node:main`` and ``python -m mpemda_ros.node`` start one main."""
    from mpemda_ros import node
    from mpemda_ros.node import shell
    assert node.main is shell.main
    assert importlib.util.find_spec('mpemda_ros.node.__main__') is not None
    scripts = [e for e in importlib.metadata.entry_points(group='console_scripts')
               if e.name == 'planner']
    if not scripts:
        pytest.skip('package not installed into this environment')
    assert [e.value for e in scripts] == ['mpemda_ros.node:main']


def test_launch_file_passes_the_wildcard_params_file():
    """The launch file passes planner.yaml, whose /** key reaches any node name or namespace."""
    text = open(os.path.join(ROOT, 'launch', 'planner.launch.py')).read()
    assert 'parameters=[params_file]' in text
    assert "os.path.join(share, 'config', 'planner.yaml')" in text
    with open(os.path.join(ROOT, 'config', 'planner.yaml')) as fh:
        assert list(yaml.safe_load(fh)) == ['/**']


def test_ament_index_finds_the_installed_share_directory():
    pytest.importorskip('ament_index_python')
    if not os.path.isdir(SHARE):
        pytest.skip('package not installed into this environment')
    code = ('from ament_index_python.packages import get_package_share_directory as g; '
            'print(g("mpemda_ros"))')
    env = dict(os.environ, AMENT_PREFIX_PATH=PREFIX)
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert os.path.realpath(out.stdout.strip()) == os.path.realpath(SHARE)


def test_resources_locate_the_paper_scene():
    from mpemda_ros import resources
    path = resources.default_scene_path()
    assert os.path.isfile(path) and path.endswith(os.path.join('config', 'paper_scene.yaml'))
    assert os.path.isfile(resources.default_params_path())


def test_launch_file_describes_the_node_with_the_params_file():
    """launch_ros is not on PyPI: check the launch file's content instead of running it."""
    text = open(os.path.join(ROOT, 'launch', 'planner.launch.py')).read()
    compile(text, 'planner.launch.py', 'exec')
    for needle in ("package='mpemda_ros'", "executable='planner'", "name='mpemda_planner'",
                   "'planner.yaml'", 'def generate_launch_description'):
        assert needle in text


def _fake_prefix(root, name, marker=True, launcher=True):
    prefix = root / name
    index = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    if marker:
        (index / 'mpemda_ros').write_text('')
    if launcher:
        lib = prefix / 'lib' / 'mpemda_ros'
        lib.mkdir(parents=True)
        (lib / 'planner').write_text('#!/bin/sh\n')
        (lib / 'planner').chmod(0o755)
    return str(prefix)


def test_planner_executable_is_found_through_the_ament_index(tmp_path, monkeypatch):
    """
    Find the planner as ros2 run does.

    lib/mpemda_ros/planner of the first AMENT_PREFIX_PATH prefix with the package's
    marker, with ament_index_python and with the search of its own.
    """
    other = _fake_prefix(tmp_path, 'other', marker=False)
    first = _fake_prefix(tmp_path, 'first')
    second = _fake_prefix(tmp_path, 'second')
    path = os.pathsep.join([other, first, second])
    expected = os.path.join(first, 'lib', 'mpemda_ros', 'planner')
    environ = {'AMENT_PREFIX_PATH': path, 'PATH': ''}
    assert ros_helpers.package_prefix(environ) == first
    assert ros_helpers.planner_executable(environ) == expected
    monkeypatch.setenv('AMENT_PREFIX_PATH', path)
    assert ros_helpers.package_prefix() == first      # ament_index_python where installed
    assert ros_helpers.planner_executable() == expected
    # Not in the index: the console script beside the interpreter, else PATH.
    beside = os.path.join(os.path.dirname(sys.executable), 'planner')
    environ = {'AMENT_PREFIX_PATH': other, 'PATH': os.path.join(first, 'lib', 'mpemda_ros')}
    assert ros_helpers.package_prefix(environ) is None
    assert ros_helpers.planner_executable(environ) == (
        beside if os.path.isfile(beside) else expected)
