"""The core benchmark (sc3k-bench's measurements without a ROS graph) and its report."""
