"""keypoint_node's worker steps for one Job: the pipeline (estimate, gate, track, teach), the
outputs, the symmetry test after them, the covariance, and the counts. Runs on the node's
inference thread (latest_worker), one job at a time, on the config snapshot it starts with
(a parameter change arriving mid-message applies to the next one, never to half of it)."""
from __future__ import annotations

import time

from sc3k_core.device import use_torch_threads
from sc3k_ros.node.stats import ObjectReport, TURN_NAMES


def process_job(node, job) -> None:
    """node: the KeypointNode (its config, pipeline, outputs, stats, health, worker)."""
    config = node.config
    node.torch_threads = use_torch_threads(config.values["batch_threads"] if len(job.clouds) > 1
                                           else config.values["threads"])
    teach = node.take_teach_request()
    taught = False
    try:
        result = node.pipeline.process(job, config.pipeline, teach)
        taught = result.taught
        if taught:
            node.get_logger().info("pose reference set from the current cloud")
    finally:
        if teach and not taught:
            node.request_teach()  # nothing to teach from: the next valid cloud teaches
    if not _report_nonfinite(node, result):
        return
    markers = config.marker_diameter if config.publish_markers else None
    node.outputs.publish(result, markers)
    reasons = [o.withheld for o in result.objects]
    node.stats.count(poses_published=reasons.count(""),
                     poses_withheld=len(reasons) - reasons.count(""),
                     poses_withheld_residual=reasons.count("residual"),
                     poses_withheld_confidence=reasons.count("confidence"))
    published = time.perf_counter()
    result, preempted, symmetry_ms = _symmetry(node, result, config)
    node.outputs.publish_covariance(result)
    latency = 1e3 * (published - job.arrival)
    node.health.processed(latency, [o.estimate.confidence for o in result.objects])
    node.stats.count(symmetry_tests_preempted=preempted)
    for o in result.objects:
        if o.decision is not None:
            node.stats.tracked((job.stream, o.instance), o.decision)
    node.stats.processed(_reports(result), job.header, latency, result.single,
                         {"tracking_ms": result.track_ms, "symmetry_ms": symmetry_ms})


def _report_nonfinite(node, result) -> bool:
    """Count the objects whose result was not finite. -> False when nothing is published (a
    single object rejected); skipped instances feed the same ERROR rule."""
    if not result.nonfinite:
        return True
    if result.single:
        node.reject("nonfinite", "non-finite result (the model's output is not finite)")
        return False
    node.stats.count(instances_nonfinite=result.nonfinite)
    node.health.nonfinite(result.nonfinite)
    node.warn(f"{result.nonfinite} instance(s) of a message skipped: non-finite result")
    return True


def _symmetry(node, result, config):
    """The symmetry axes, after the poses are out. A single object waits for them (they go in
    its covariance); with instances they only reach /diagnostics, so a newer message waiting
    stops the test. Either way a failure costs only the axes: the poses are already out, so
    it is an error (counted, warned), not a rejected message, and the covariance and the
    processed count still follow. -> (result, preempted, ms or None when not run)."""
    t0 = time.perf_counter()
    try:
        result, preempted = node.pipeline.symmetry_axes(
            result, config.pipeline, stop=(lambda: False) if result.single
            else node.worker.waiting)
    except Exception as exc:  # a bug in the test must not take back what was published
        text = f"symmetry test failed after publishing: {type(exc).__name__}: {exc}"
        node.stats.count(errors=1)
        node.health.error(text)
        node.warn(text)
        return result, 0, None
    ran = config.pipeline.report_symmetries and any(o.axes is not None for o in result.objects)
    return result, preempted, 1e3 * (time.perf_counter() - t0) if ran else None


def _reports(result) -> list:
    return [ObjectReport(o.instance, o.estimate.num_input_points, o.estimate.pose.residual,
                         o.estimate.confidence, o.estimate.pose_confidence, o.withheld,
                         o.turn, o.axes, tuple((TURN_NAMES[h.turn], h.probability)
                                               for h in o.hypotheses[1:]))
            for o in result.objects]
