"""keypoint_node's parts on their own, with real parts: the latest-only worker, message
decoding into jobs, the worker's steps on a real in-process KeypointNode (the bundled model,
real publishers, real subscriptions in the same process), the statistics and the outputs.
The end-to-end behaviour over DDS against the node process: test_node*.py."""
import threading
import time

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from conftest import KEYPOINTNET
from msg_tools.builders import xyz_to_cloud
from msg_tools.hypotheses import hypotheses_of
from sc3k_core.data.readers import read_keypointnet
from sc3k_core.geometry import random_rotations
from sc3k_core.inference.settings import EstimatorSettings
from sc3k_core.tracking.pipeline import FramePipeline, Job, PipelineConfig
from sc3k_ros.node.jobs import decode_job, LabelError, stream_time
from sc3k_ros.node.latest_worker import LatestWorker
from sc3k_ros.node.stats import MAX_STREAMS, NodeStats, object_values, ObjectReport
from sc3k_ros.tools.harness import ensure_ros

pytestmark = pytest.mark.timeout(300)


def _wait(predicate, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


# --- latest_worker ------------------------------------------------------------------------


def test_a_job_arriving_while_one_runs_replaces_the_waiting_one():
    """The latest-only promise: with a job running, a second one waits; a third replaces it
    (submit says so: the caller counts a drop), and the worker then runs the third."""
    release, started, handled = threading.Event(), threading.Event(), []

    def handle(job):
        started.set()
        release.wait(10)
        handled.append(job)
    worker = LatestWorker(handle, lambda exc: None)
    try:
        assert worker.submit("first") is False
        assert started.wait(5)
        assert worker.submit("second") is False  # waits: nothing replaced
        assert worker.waiting()
        assert worker.submit("third") is True  # replaced "second", which never ran
        release.set()
        assert _wait(lambda: len(handled) == 2)
        assert handled == ["first", "third"] and not worker.waiting()
    finally:
        release.set()
        worker.stop()


def test_an_error_in_one_job_is_reported_and_the_worker_goes_on():
    errors, handled = [], []

    def handle(job):
        if job == "bad":
            raise ValueError("boom")
        handled.append(job)
    worker = LatestWorker(handle, errors.append)
    try:
        worker.submit("bad")
        assert _wait(lambda: errors)
        worker.submit("good")
        assert _wait(lambda: handled == ["good"])
        assert [str(e) for e in errors] == ["boom"]
    finally:
        worker.stop()


# --- jobs ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clouds():
    return [r.points for r in read_keypointnet(KEYPOINTNET, "bathtub", "test")]


def test_a_single_object_message_becomes_one_prepared_cloud(clouds):
    ensure_ros()
    from std_msgs.msg import Header
    msg = xyz_to_cloud(clouds[0], Header(frame_id="cam"))
    msg.header.stamp.sec = 7
    decoded = decode_job(msg, "", 10**6, 32, 8, 1.5, stream_time(msg.header, 99.0))
    job = decoded.job
    assert job.instances is None and len(job.clouds) == 1 and decoded.counts == {}
    assert job.stream == "cam" and job.arrival == 1.5 and job.stamp_s == 7.0
    assert len(job.clouds[0].points) == len(clouds[0])
    msg.header.stamp.sec = 0  # a publisher that leaves the stamp zero: the node's clock
    assert stream_time(msg.header, 99.0) == 99.0


def test_instances_are_split_small_ones_skipped_and_the_cap_counted(clouds):
    ensure_ros()
    from std_msgs.msg import Header
    pts = np.concatenate([clouds[0], clouds[1] + 3.0, clouds[2][:10] - 3.0, clouds[3] + 6.0])
    labels = np.concatenate([np.full(len(clouds[0]), 4), np.full(len(clouds[1]), 2),
                             np.full(10, 9), np.full(len(clouds[3]), 7)]).astype(np.float32)
    labels[-1] = np.nan  # one unusable label (of instance 7): dropped and counted
    msg = xyz_to_cloud(pts, Header(frame_id="cam"), fields={"label": labels})
    decoded = decode_job(msg, "label", 10**7, 32, 2, 0.0, 0.0)
    # 9 has 10 points (< 32): skipped; of 4, 2 and 7 (one point fewer) the 2 largest are
    # kept, in id order
    assert decoded.job.instances == [2, 4]
    assert decoded.counts["instances_skipped_small"] == 1
    assert decoded.counts["instances_skipped_cap"] == 1
    assert decoded.counts["label_dropped_nonfinite"] == 1
    bad = xyz_to_cloud(pts[:50], Header(frame_id="cam"),
                       fields={"label": np.full(50, np.nan, np.float32)})
    with pytest.raises(LabelError, match="no point has a usable 'label' label"):
        decode_job(bad, "label", 10**7, 32, 2, 0.0, 0.0)


# --- stats --------------------------------------------------------------------------------


def test_stats_count_snapshot_and_keep_a_bounded_number_of_streams():
    from sc3k_core.tracking.filter import TrackDecision, TrackerSettings
    assert MAX_STREAMS == TrackerSettings.max_tracks  # one source for both caps
    stats = NodeStats()
    stats.count(received=3, dropped=1)
    stats.reject("format")
    decision = TrackDecision(2, np.eye(3), True, False, 0.9, 0.0, 0.5, np.eye(4)[0])
    for k in range(MAX_STREAMS + 5):
        stats.tracked((f"cam{k}", None), decision)
    snap = stats.snapshot()
    assert snap.counters["received"] == 3 and snap.counters["dropped"] == 1
    assert snap.counters["rejected"] == 1 and snap.reasons == {"format": 1}
    assert snap.counters["tracks_started"] == MAX_STREAMS + 5
    assert snap.counters["tracking_turned"] == MAX_STREAMS + 5
    assert snap.streams[0][0] == (f"cam{MAX_STREAMS + 4}", None)  # newest first
    report = ObjectReport(3, 1500, 0.02, 0.8, 0.95, "", 2, np.zeros((0, 3)), (("y", 0.25),))
    values = object_values([report])
    assert values["instance_3_alternatives"] == "y 0.250"
    assert values["instance_3_turn"] == "y" and values["instance_3_symmetry_axes"] == "none"


# --- the worker's steps and the outputs, on a real in-process node -----------------------


@pytest.fixture(scope="module")
def node():
    ensure_ros()
    from sc3k_ros.node.keypoint_node import KeypointNode
    n = KeypointNode(namespace="/parts", parameter_overrides=[
        Parameter("min_pose_confidence", value=0.0), Parameter("publish_markers", value=False),
        Parameter("threads", value=1)])
    yield n
    n.destroy_node()


class Inbox:
    """Real subscriptions to the node's outputs in this process, spun on demand."""

    def __init__(self, topics: dict):
        self.node = Node("parts_inbox", namespace="/parts")
        self.got = {t: [] for t in topics}
        for topic, kind in topics.items():
            self.node.create_subscription(kind, topic, self.got[topic].append, 10)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)

    def until(self, predicate, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not predicate():
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def _message(points, frame: str):
    from std_msgs.msg import Header
    return xyz_to_cloud(points.astype(np.float32), Header(frame_id=frame))


def test_a_failing_symmetry_test_after_publishing_keeps_the_message_processed(node, clouds,
                                                                              monkeypatch):
    """Single-object mode, the symmetry test raising after the pose is out: an error
    (counted, in the health window), not a rejection; pose_with_covariance still goes out and
    the message counts as processed, as the pose that was sent does."""
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from sc3k_ros.node.work import process_job
    inbox = Inbox({"pose": PoseStamped, "pose_with_covariance": PoseWithCovarianceStamped})
    try:
        inbox.until(lambda: node.count_subscribers("/parts/pose") > 0, 5)

        def broken(result, config, stop=lambda: False):
            raise RuntimeError("symmetry test broke")
        monkeypatch.setattr(node.pipeline, "symmetry_axes", broken)
        before = node.stats.snapshot().counters
        job = decode_job(_message(clouds[0], "broken_cam"), "", 10**6, 32, 8,
                         time.perf_counter(), 1.0).job
        process_job(node, job)
        after = node.stats.snapshot().counters
        assert after["processed"] == before["processed"] + 1
        assert after["errors"] == before["errors"] + 1
        assert after["rejected"] == before["rejected"]
        assert after["poses_published"] == before["poses_published"] + 1
        assert inbox.until(lambda: inbox.got["pose"] and inbox.got["pose_with_covariance"])
        assert inbox.got["pose_with_covariance"][-1].header.frame_id == "broken_cam"
        summary = node.health.summary(60.0)
        assert summary.late_errors == 1 and "symmetry test broke" in summary.last_error
    finally:
        inbox.close()


def test_clouds_arriving_while_one_is_processed_are_dropped_but_the_newest(node, clouds,
                                                                           monkeypatch):
    """The node's latest-only promise end to end through its subscription callback: while a
    message is in the pipeline, the second one waits, a third replaces it (counted as
    dropped), and the node then processes the third."""
    release, started = threading.Event(), threading.Event()
    real = node.pipeline.process

    def slow(job, config, teach=False):
        started.set()
        release.wait(20)
        return real(job, config, teach)
    monkeypatch.setattr(node.pipeline, "process", slow)
    before = node.stats.snapshot().counters
    try:
        node._on_cloud(_message(clouds[0], "latest_1"))
        assert started.wait(10)
        node._on_cloud(_message(clouds[1], "latest_2"))
        node._on_cloud(_message(clouds[2], "latest_3"))
        release.set()
        assert _wait(lambda: node.stats.snapshot().counters["processed"]
                     == before["processed"] + 2, 30)
    finally:
        release.set()
    snap = node.stats.snapshot()
    assert snap.counters["dropped"] == before["dropped"] + 1
    assert snap.counters["received"] == before["received"] + 3
    assert snap.header.frame_id == "latest_3"


def test_outputs_of_a_labelled_message_keep_poses_keypoints_and_hypotheses_paired(node,
                                                                                  clouds):
    """Instances through the real pipeline and OutputPublishers: the published instances'
    keypoints and poses in ascending id, the withheld one's keypoints apart, and one
    hypothesis row per pose and declared alternative of every instance (withheld ones too,
    flagged)."""
    from geometry_msgs.msg import PoseArray
    from sensor_msgs.msg import PointCloud2
    inbox = Inbox({"keypoints": PointCloud2, "poses": PoseArray,
                   "keypoints_withheld": PointCloud2, "pose_hypotheses": PointCloud2})
    try:
        inbox.until(lambda: node.count_subscribers("/parts/pose_hypotheses") > 0, 5)
        est = node.estimator
        R = random_rotations(3, "so3", np.random.default_rng(4))
        prepared = [est.prepare((c @ r.T).astype(np.float32)) for c, r in zip(clouds, R)]
        job = Job(_message(clouds[0], "multi").header, "multi", prepared, [5, 1, 9], 0.0, 0.0)
        result = node.pipeline.process(job, node.config.pipeline)
        # withhold instance 9 by hand, as the gate would
        objects = [o._replace(withheld="confidence") if o.instance == 9 else o
                   for o in result.objects]
        node.outputs.publish(result._replace(objects=objects), None)
        assert inbox.until(lambda: all(inbox.got[t] for t in inbox.got))
        poses, kp = inbox.got["poses"][-1], inbox.got["keypoints"][-1]
        assert len(poses.poses) == 2 and kp.width == 2 * est.num_keypoints
        assert inbox.got["keypoints_withheld"][-1].width == est.num_keypoints
        rows = hypotheses_of(inbox.got["pose_hypotheses"][-1])
        assert [r["instance"] for r in rows] == [5, 5, 1, 1, 9, 9]  # pose + the turn about y
        assert [r["published"] for r in rows] == [True, True, True, True, False, False]
    finally:
        inbox.close()


def test_one_message_runs_on_one_settings_snapshot(clouds):
    """The pipeline reads every estimator setting from the config it is given, never from
    the estimator's own (which a parameter change may replace mid-message): the promise's
    turns, the hypotheses and the gate's threshold all follow the snapshot."""
    from sc3k_core.inference.estimator import KeypointEstimator
    est = KeypointEstimator.from_checkpoint(device="cpu")
    est.configure(symmetric_turns=())  # what the estimator itself holds: the strict promise
    pipe = FramePipeline(est, None)
    job = Job(None, "cam", [est.prepare(clouds[0])], None, 0.0, 0.0)
    snapshot = PipelineConfig(estimator=EstimatorSettings(), min_pose_confidence=-1.0,
                              report_symmetries=False)
    result = pipe.process(job, snapshot)
    assert result.turns == ("y",) and len(result.objects[0].hypotheses) == 2
    assert pipe.confidence_threshold(snapshot) == est.gate.for_group("y").threshold
    strict = pipe.process(job, PipelineConfig(report_symmetries=False))  # no snapshot given
    assert strict.turns == () and len(strict.objects[0].hypotheses) == 1
