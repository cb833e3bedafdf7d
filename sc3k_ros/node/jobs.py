"""A PointCloud2 -> a Job for the pipeline (sc3k_core.tracking.pipeline), with no node: decoding
(msg_tools.cloud_decode), instance splitting (msg_tools.instances) and each object's
preparation (finite, min_points, normalised), done once, on arrival, so rejections are
counted exactly and the worker does not repeat the work."""
from __future__ import annotations

from typing import NamedTuple

from msg_tools.cloud_decode import cloud_to_xyz
from msg_tools.instances import check_labels, split_instances
from sc3k_core.preprocess import InputError, prepare_finite
from sc3k_core.tracking.pipeline import Job


class LabelError(ValueError):
    """No point of a message carries a usable instance label."""


class DecodedJob(NamedTuple):
    job: Job
    counts: dict  # what decoding counted: label_dropped_*, instances_skipped_*, _degenerate


def decode_job(msg, instance_field: str, max_points: int, min_points: int,
               max_instances: int, arrival: float, stamp_s: float) -> DecodedJob:
    """msg -> its Job. Raises CloudFormatError (msg_tools), InputError (a single object that
    cannot be used) or LabelError (no usable instance label); an instance that cannot be
    used is skipped and counted instead."""
    decoded = cloud_to_xyz(msg, max_points=max_points, field=instance_field or None)
    base = Job(msg.header, msg.header.frame_id, [], None, arrival, stamp_s)
    if not instance_field:
        return DecodedJob(base._replace(clouds=[prepare_finite(decoded.xyz, min_points)]), {})
    labels = check_labels(decoded.values)
    counts = {f"label_dropped_{k}": v for k, v in labels.dropped.items()}
    if len(labels.ids) == 0:
        dropped = ", ".join(f"{k} {v}" for k, v in labels.dropped.items())
        raise LabelError(f"no point has a usable '{instance_field}' label (integers "
                         f"0..2^32-1; dropped: {dropped})")
    xyz = decoded.xyz[labels.keep]
    split = split_instances(labels.ids, min_points, max_instances)
    clouds, instances, degenerate = [], [], 0
    for instance, index in split.groups:
        try:
            clouds.append(prepare_finite(xyz[index], min_points))
            instances.append(instance)
        except InputError:  # e.g. all points of one object coincide: skip that object
            degenerate += 1
    counts.update(instances_skipped_small=split.skipped_small,
                  instances_skipped_cap=split.skipped_cap, instances_degenerate=degenerate)
    return DecodedJob(base._replace(clouds=clouds, instances=instances), counts)


def stream_time(header, now_s: float) -> float:
    """Seconds on the stream's own clock (the header stamp), so tracking sees the sensor's
    timing, not the transport's; now_s (the node's clock) when the publisher leaves the stamp
    zero."""
    t = header.stamp.sec + 1e-9 * header.stamp.nanosec
    return t if t > 0 else now_s
