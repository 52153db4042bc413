"""scim_ros: open-world semantic scene understanding (SCIM) as a ROS 2 node graph.

The ROS-free algorithms live in the subpackages named after the steps of the method; :mod:`scim_ros.ros` holds the thin rclpy nodes.
"""

__version__ = "0.2.0"
