"""Locate the files the package installs under share/mpemda_ros (no rclpy needed)."""

import os
import sys

PACKAGE_NAME = 'mpemda_ros'


def share_directory() -> str:
    """
    Return the package's share directory.

    Looked up, in order, in the ament index (a ROS install or workspace, when
    ``AMENT_PREFIX_PATH`` is set), under ``sys.prefix/share/mpemda_ros`` (``pip install .``
    into a venv) and in the source tree next to the package (running from a checkout).

    Returns
    -------
    str
        An existing directory holding ``config/`` and ``launch/``.

    Raises
    ------
    FileNotFoundError
        If none of the candidates holds ``config/paper_scene.yaml``.

    """
    candidates = []
    if os.environ.get('AMENT_PREFIX_PATH'):
        try:
            # Imported here: an optional dependency, present in a ROS installation only.
            from ament_index_python.packages import get_package_share_directory
            candidates.append(get_package_share_directory(PACKAGE_NAME))
        except (ImportError, LookupError, OSError):
            pass
    candidates.append(os.path.join(sys.prefix, 'share', PACKAGE_NAME))
    candidates.append(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    for candidate in candidates:
        if os.path.isfile(os.path.join(candidate, 'config', 'paper_scene.yaml')):
            return candidate
    raise FileNotFoundError(
        'cannot find the share directory of mpemda_ros (looked in: %s)' % ', '.join(candidates))


def default_scene_path() -> str:
    """Return the path of the installed paper scene, ``config/paper_scene.yaml``."""
    return os.path.join(share_directory(), 'config', 'paper_scene.yaml')


def default_params_path() -> str:
    """Return the path of the installed node parameters, ``config/planner.yaml``."""
    return os.path.join(share_directory(), 'config', 'planner.yaml')
