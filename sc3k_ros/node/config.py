"""keypoint_node's configuration: one frozen object made from the parameter values.

The node reads its parameters once into a NodeConfig (every check runs here: the node's own
and the estimator's, so a start-up or a change is validated once) and swaps the whole object
on an accepted change; everything downstream reads typed fields of the snapshot it was given,
never a string-keyed dict. No node machinery here, so it is testable on its own.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

from sc3k_core.inference.settings import EstimatorSettings, SettingsError
from sc3k_core.tracking.filter import PoseTracker, TrackerSettings
from sc3k_core.tracking.pipeline import PipelineConfig
from sc3k_ros.node.diagnostics import Thresholds
from sc3k_ros.node.params import (PARAMETERS, ParameterValueError, TRACK_RESET_PARAMETERS,
                                  turns_from_parameter, up_from_parameter, validate_parameter)


@dataclass(frozen=True)
class TrackingConfig:
    """tracking_* parameters: how a new PoseTracker is made."""

    settings: TrackerSettings

    def new_tracker(self) -> PoseTracker:
        return PoseTracker(self.settings)


@dataclass(frozen=True)
class NodeConfig:
    values: Mapping  # every parameter's value (read-only), as the node declared it
    estimator: EstimatorSettings
    pipeline: PipelineConfig
    tracking: TrackingConfig | None  # None: tracking off
    health: Thresholds
    instance_field: str  # "" = one object per message
    max_points: int
    max_instances: int
    publish_markers: bool
    marker_diameter: float
    warn_throttle_sec: float

    @classmethod
    def from_parameters(cls, values: Mapping) -> "NodeConfig":
        """Check and convert parameter values (name -> value, every name of PARAMETERS).
        ParameterValueError / SettingsError with the reason for a value the node refuses."""
        missing = sorted(set(PARAMETERS) - set(values))
        if missing:
            raise ParameterValueError(f"missing parameter(s): {', '.join(missing)}")
        for name in PARAMETERS:
            validate_parameter(name, values[name])
        v = dict(values)
        settings = EstimatorSettings(
            num_points=int(v["num_points"]), decimation=v["decimation"],
            precision=v["precision"], min_points=int(v["min_points"]),
            frame_rescore=int(v["frame_rescore"]), up=up_from_parameter(v["up_axis"]),
            pose_rotation=str(v["pose_rotation"]),
            symmetric_turns=turns_from_parameter(v["symmetric_turns"]))
        tracking = TrackingConfig(TrackerSettings(
            rate_deg_s=float(v["tracking_rate_deg_s"]), noise_deg=float(v["tracking_noise_deg"]),
            max_gap_s=float(v["tracking_max_gap_sec"]),
            motion_check=float(v["tracking_motion_check"]),
            smoothing=float(v["tracking_smoothing"]))) if v["tracking"] else None
        health = Thresholds(
            stale_input_sec=v["diag_stale_input_sec"], window_sec=v["diag_window_sec"],
            reject_warn_ratio=v["diag_reject_warn_ratio"],
            drop_warn_ratio=v["diag_drop_warn_ratio"],
            latency_budget_ms=v["diag_latency_budget_ms"],
            confidence_warn=v["diag_confidence_warn"])
        return cls(MappingProxyType(v), settings,
                   PipelineConfig(estimator=settings,
                                  max_pose_residual=float(v["max_pose_residual"]),
                                  min_pose_confidence=float(v["min_pose_confidence"]),
                                  report_symmetries=bool(v["report_symmetries"])),
                   tracking, health, str(v["instance_field"]), int(v["max_points"]),
                   int(v["max_instances"]), bool(v["publish_markers"]),
                   float(v["marker_diameter"]), float(v["warn_throttle_sec"]))

    def changed(self, changes: Mapping) -> "NodeConfig":
        """The config with these parameter values, checked (names that are not the node's
        are ignored)."""
        return NodeConfig.from_parameters({**self.values, **{
            k: val for k, val in changes.items() if k in PARAMETERS}})

    def new_tracker(self) -> PoseTracker | None:
        """A new, empty tracker for this config (None: tracking off)."""
        return None if self.tracking is None else self.tracking.new_tracker()

    def frame_decision(self) -> tuple:
        """What the tracks depend on (node_params.TRACK_RESET_PARAMETERS): when it changes
        the tracks describe another decision and are dropped. up_axis compared as the prior
        it means ([] = None)."""
        return tuple(up_from_parameter(self.values[n]) if n == "up_axis" else self.values[n]
                     for n in TRACK_RESET_PARAMETERS)


__all__ = ["NodeConfig", "TrackingConfig", "ParameterValueError", "SettingsError"]
