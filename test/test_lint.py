"""
The lint rule that the ament tests leave out: the package's public API has docstrings.

test_flake8.py and test_pep257.py run ament_flake8 and ament_pep257 over the whole tree as
a ROS machine does; both ignore missing docstrings (D100-D107). This house rule asks for
one on every public module, class, method and function of the package and the launch
file (magic methods and __init__ excepted).
"""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_public_api_has_docstrings() -> None:
    """Find a docstring on every public module, class and function of the package."""
    result = subprocess.run([sys.executable, '-m', 'pydocstyle',
                             '--select=D100,D101,D102,D103,D104,D106', 'mpemda_ros', 'launch'],
                            cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, 'pydocstyle found:\n' + result.stdout + result.stderr
