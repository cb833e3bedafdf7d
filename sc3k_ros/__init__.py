"""sc3k_ros: the rclpy wiring around sc3k_core's KeypointEstimator."""
