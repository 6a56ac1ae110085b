"""Build and install mpemda_ros as an ament_python package (colcon) or with pip (venv)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'mpemda_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench', 'bench.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', sorted(glob('config/*.yaml'))),
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
        # ros2 run looks for executables in <prefix>/lib/<package>; pip puts console
        # scripts in <prefix>/bin, so a launcher is installed here as well.
        ('lib/' + package_name, ['scripts/planner', 'scripts/managed_planner']),
    ],
    # ROS client libraries (rclpy and the message packages) come from the ROS distro or,
    # in a venv, from the ROS wheels that scripts/bootstrap.sh installs: never from here.
    install_requires=['setuptools', 'numpy', 'scipy', 'PyYAML', 'threadpoolctl'],
    extras_require={
        # The compiled hot paths (mpemda_ros/kernels.py): optional, the numpy path runs
        # where numba has no wheel; rosdep installs it (package.xml: python3-numba).
        'compiled': ['numba>=0.58'],
        'plot': ['matplotlib'],
        'test': ['pytest', 'hypothesis', 'flake8', 'flake8-quotes', 'pydocstyle', 'psutil',
                 'pytransform3d'],
    },
    zip_safe=True,
    maintainer='mpemda_ros developers',
    maintainer_email='mpemda-ros@example.com',
    description='MPE-MDA path planning for hyper-redundant follow-the-leader manipulators.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'planner = mpemda_ros.node:main',
            'managed_planner = mpemda_ros.node.managed:main',
            'mpemda-plan = mpemda_ros.cli:main',
        ],
    },
)
