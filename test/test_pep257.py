"""pep257 as a ROS machine runs it: ament_pep257 over the package root and test/."""

from ament_pep257.main import main
import pytest


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257() -> None:
    """Find no docstring error in the tree (the 'ament' convention of pep257)."""
    rc = main(argv=['.', 'test'])
    assert rc == 0, 'Found code style errors / warnings'
