"""``python -m mpemda_ros.node``: run the node (as the console script ``planner``)."""

import sys

from mpemda_ros.node.shell import main

sys.exit(main())
