"""sc3k_core: framework-free SC3K (network, losses, trainer, metrics, estimator).

Imports numpy, scipy, torch and light I/O libraries only; never rclpy or ROS message packages.
"""
__version__ = "0.26.0"  # the package version (setup.py, package.xml)
