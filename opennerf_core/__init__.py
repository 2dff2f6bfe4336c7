"""ros2-opennerf's algorithm: Open-NeRF integrate-and-distill, free of ROS.

Nothing in this package imports a ROS package; the node and the bag tools convert messages to the typed numpy
objects of :mod:`opennerf_core.types` and call plain functions here.
"""

__version__ = "0.1.0"
