"""flake8 as a ROS machine runs it: ament_flake8 over the package root, with its own config."""

from ament_flake8.main import main_with_errors
import pytest


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8() -> None:
    """Find no flake8 error in the tree (ament_flake8.ini: 99 columns, google imports)."""
    rc, errors = main_with_errors(argv=[])
    assert rc == 0, \
        'Found %d code style errors / warnings:\n' % len(errors) + \
        '\n'.join(errors)
