"""keypoint_node and its parts: parameters, configuration, message decoding, the latest-only
worker, the worker's steps, outputs, statistics and diagnostics."""
