"""keypoint_node's output topics and what goes on them for a processed message
(sc3k_core.tracking.pipeline.FrameResult), single-object and instance mode.

Single object: `keypoints` (x, y, z, id) always, `pose` unless the trust gate withheld it,
`markers`; after the symmetry test, `pose_with_covariance` always (a withheld pose with its
covariance inflated: msg_tools.covariance.withheld_covariance). Both modes: `pose_hypotheses`,
one row per object's pose and per declared alternative, with their probabilities
(msg_tools.hypotheses). Instances: `keypoints` with an
instance field and a `poses` PoseArray of the published poses, both in ascending instance id
(poses[i] belongs to the i-th instance of the keypoint cloud), and the withheld instances'
keypoints on `keypoints_withheld` (same fields); an empty message (all instances skipped)
still publishes empty outputs: downstream sees the frame.
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
import numpy as np
from rclpy.qos import (qos_profile_sensor_data, QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile,
                       QoSReliabilityPolicy)
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from msg_tools.builders import (instance_keypoints_to_cloud, instance_markers, keypoints_to_cloud,
                                keypoints_to_markers, pose_to_msg, pose_with_covariance_to_msg,
                                poses_to_array)
from msg_tools.covariance import pose_covariance, withheld_covariance
from msg_tools.hypotheses import hypotheses_to_cloud


OUTPUT_QOS = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=10,
                        reliability=QoSReliabilityPolicy.RELIABLE,
                        durability=QoSDurabilityPolicy.VOLATILE)


def input_qos(reliability: str, depth: int) -> QoSProfile:
    """cloud_in's QoS: sensor data's durability, keep last `depth`, best effort or reliable."""
    return QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=QoSReliabilityPolicy.BEST_EFFORT if reliability ==
                      "best_effort" else QoSReliabilityPolicy.RELIABLE,
                      durability=qos_profile_sensor_data.durability)


class OutputPublishers:
    """The node's output topics, and what goes on them for a processed message."""

    def __init__(self, node):
        pub = node.create_publisher
        self.keypoints = pub(PointCloud2, "keypoints", OUTPUT_QOS)
        self.keypoints_withheld = pub(PointCloud2, "keypoints_withheld", OUTPUT_QOS)
        self.pose = pub(PoseStamped, "pose", OUTPUT_QOS)
        self.poses = pub(PoseArray, "poses", OUTPUT_QOS)
        self.pose_cov = pub(PoseWithCovarianceStamped, "pose_with_covariance", OUTPUT_QOS)
        self.hypotheses = pub(PointCloud2, "pose_hypotheses", OUTPUT_QOS)
        self.markers = pub(MarkerArray, "markers", OUTPUT_QOS)
        self.diagnostics = pub(DiagnosticArray, "/diagnostics", 10)

    def publish(self, result, markers: float | None) -> None:
        """The message's keypoints and pose(s), and every pose's hypotheses (markers: their
        diameter, None = off)."""
        header = result.job.header
        self.hypotheses.publish(hypotheses_to_cloud(hypothesis_rows(result), header))
        if result.single:
            return self._single(header, result.objects[0], markers)
        kept = [o for o in result.objects if not o.gated]
        withheld = [o for o in result.objects if o.gated]
        kp, ids = _stacked(kept)
        self.keypoints.publish(instance_keypoints_to_cloud(kp, ids, header))
        self.poses.publish(poses_to_array([(o.estimate.pose.R, o.estimate.pose.t)
                                           for o in kept], header))
        self.keypoints_withheld.publish(instance_keypoints_to_cloud(*_stacked(withheld), header))
        if markers is not None:
            self.markers.publish(instance_markers(*_stacked(result.objects), header, markers))

    def _single(self, header, obj, markers: float | None) -> None:
        est = obj.estimate
        self.keypoints.publish(keypoints_to_cloud(est.keypoints, header))
        if not obj.gated:
            self.pose.publish(pose_to_msg(est.pose.R, est.pose.t, header))
        if markers is not None:
            self.markers.publish(keypoints_to_markers(est.keypoints, header, markers))

    def publish_covariance(self, result) -> None:
        """Single object, after the symmetry test: the same pose with its covariance (the
        residual, measured in the cloud's unit sphere, brought back to the input's units by
        its radius, whichever reference is used; the frame confidence; the symmetry axes)."""
        if not result.single:
            return
        obj = result.objects[0]
        est = obj.estimate
        cov = pose_covariance(est.pose.residual, est.normalization.scale, est.confidence,
                              obj.axes, [(h.axis, h.probability) for h in obj.hypotheses[1:]])
        if obj.gated:
            cov = withheld_covariance(cov)
        self.pose_cov.publish(pose_with_covariance_to_msg(est.pose.R, est.pose.t, cov,
                                                          result.job.header))


def hypothesis_rows(result) -> list:
    """hypotheses_to_cloud's rows of a FrameResult: per object (instance 0 in single-object
    mode), its pose and declared alternatives."""
    return [(o.instance or 0, rank, h.turn, h.R, h.t, h.probability,
             o.estimate.pose_confidence, int(not o.gated))
            for o in result.objects for rank, h in enumerate(o.hypotheses)]


def _stacked(objects: list) -> tuple[np.ndarray, list]:
    """(keypoints (M, K, 3), instance ids) of objects (empty: (0, 0, 3), [])."""
    if not objects:
        return np.zeros((0, 0, 3)), []
    return np.array([o.estimate.keypoints for o in objects]), [o.instance for o in objects]
