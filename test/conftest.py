"""Shared pytest setup: DDS traffic kept on this machine, and the paper's scene and problem."""

import os

from mpemda_ros import kernels
from mpemda_ros.problem import PlanningProblem
from mpemda_ros.scene import load_scene, Scene
import pytest

# Tests that open DDS participants must not see other runs: the README's test command
# sets these; this keeps a plain `pytest` run just as contained.
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(101 + os.getpid() % 100))

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: The paper's scene (Table 1, Fig. 2) of this source tree.
PAPER_SCENE_FILE = os.path.join(ROOT, 'config', 'paper_scene.yaml')


def _problem_for(scene: Scene, **config) -> PlanningProblem:
    """Return the problem of ``scene`` (its start, goal, feed) with PlannerConfig changes."""
    return PlanningProblem.from_scene(scene, **config)


@pytest.fixture(scope='session')
def paper_scene() -> Scene:
    """Return the paper's scene, loaded once (scenes are immutable)."""
    return load_scene(PAPER_SCENE_FILE)


@pytest.fixture(scope='session')
def paper_problem(paper_scene) -> PlanningProblem:
    """Return the paper's problem with PlannerConfig's defaults (ES3, n = 1.5)."""
    return _problem_for(paper_scene)


@pytest.fixture(scope='session')
def problem_for():
    """Return ``f(scene, **config)``, the problem of a scene with PlannerConfig changes."""
    return _problem_for


def pytest_sessionstart(session) -> None:
    """Load the compiled path before the first test (unless MPEMDA_COMPILED=off)."""
    # In a fresh clone numba compiles the kernels once (seconds, holding the GIL): in the
    # background of the first tests it starved their planners' wall-clock bounds.
    if kernels.mode() != 'off':
        kernels.load()
