"""ROS message <-> numpy conversions (no torch, no node machinery).

``cloud_decode`` is pure numpy and works on any object shaped like sensor_msgs/PointCloud2
(rclpy messages, rosbags messages); ``builders`` creates ROS messages.
"""
from .cloud_decode import cloud_to_xyz, CloudFormatError, DecodedCloud  # noqa: F401
