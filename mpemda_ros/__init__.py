"""
MPE-MDA path planning for hyper-redundant follow-the-leader manipulators.

The pure core (scene, potential, selection, planners, follow, cables, evaluation) uses numpy
and scipy only; ``conversions`` and ``node`` are the ROS 2 shell around it.
"""

__version__ = '0.1.0'
