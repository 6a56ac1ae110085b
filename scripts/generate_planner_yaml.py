"""
Write config/planner.yaml from the node's parameter table (mpemda_ros/node/parameters.py).

Run from the repository root after changing a parameter or a default:
``.venv/bin/python scripts/generate_planner_yaml.py``. test/test_parameters.py fails
while the committed file differs from this output.
"""

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from mpemda_ros.node import parameters  # noqa: E402  (the checkout's package)


def main() -> None:
    """Write the file."""
    path = os.path.join(ROOT, 'config', 'planner.yaml')
    with open(path, 'w') as fh:
        fh.write(parameters.parameters_yaml())
    print('wrote %s' % path)


if __name__ == '__main__':
    main()
