"""The ament_python package layout: package.xml, setup files, installed data and launcher."""

import configparser
import importlib.metadata
import importlib.util
import os
import stat
import subprocess
import sys
import xml.etree.ElementTree as ElementTree

import pytest
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARE = os.path.join(sys.prefix, 'share', 'mpemda_ros')


def test_package_xml_is_format_3_ament_python_with_the_dependencies():
    root = ElementTree.parse(os.path.join(ROOT, 'package.xml')).getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == 'mpemda_ros'
    assert root.find('export').findtext('build_type') == 'ament_python'
    exec_depends = {e.text for e in root.findall('exec_depend')}
    assert exec_depends >= {
        'rclpy', 'nav_msgs', 'sensor_msgs', 'geometry_msgs', 'std_msgs', 'trajectory_msgs',
        'visualization_msgs', 'diagnostic_msgs', 'std_srvs', 'python3-numpy',
        'python3-scipy', 'python3-yaml'}
    test_depends = {e.text for e in root.findall('test_depend')}
    assert {'python3-pytest', 'python3-flake8', 'python3-pydocstyle'} <= test_depends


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
    marker = os.path.join(sys.prefix, 'share', 'ament_index', 'resource_index', 'packages',
                          'mpemda_ros')
    assert os.path.isfile(marker)
    launcher = os.path.join(sys.prefix, 'lib', 'mpemda_ros', 'planner')
    assert os.stat(launcher).st_mode & stat.S_IXUSR
    # The launcher that `ros2 run` would start runs the node module with this venv's python.
    text = open(launcher).read()
    assert '-m mpemda_ros.node' in text and '../../bin/python3' in text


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
    env = dict(os.environ, AMENT_PREFIX_PATH=sys.prefix)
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
