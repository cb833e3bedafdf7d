"""Save and load a KeypointModel (+ optimiser state for resuming) as an sc3k checkpoint."""
from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from sc3k_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from sc3k_core.config import Config, ConfigError
from sc3k_core.inference.model import KeypointModel


_OPTIM_PREFIX = "optim/"
# What an unaligned checkpoint written without model.up_sign says of its frame's up
OLD_UNALIGNED_UP = ("canonical up: not known (the checkpoint was written before a run read its "
                    "frame's up); the node's up_axis is not used with this model")


class LoadedModel(NamedTuple):
    model: KeypointModel  # in eval mode, on the requested device
    reference: np.ndarray  # (K, 3) float32 pose reference keypoints, normalised object frame
    meta: dict  # checkpoint metadata (config, epoch, data, ...)
    optimizer_state: dict | None  # for --resume; None in checkpoints saved without it


def save_model(path: str | Path, model: KeypointModel, cfg: Config,
               reference_keypoints: np.ndarray, meta: dict | None = None,
               optimizer: torch.optim.Optimizer | None = None) -> None:
    """reference_keypoints: (K, 3) in the normalised object frame, the pose's reference."""
    tensors = {f"model/{k}": v for k, v in model.state_dict().items()}
    tensors["reference_keypoints"] = torch.as_tensor(np.asarray(reference_keypoints, np.float32))
    info = dict(meta or {})
    info["config"] = cfg.to_dict()
    if optimizer is not None:
        state = optimizer.state_dict()
        for idx, pstate in state["state"].items():
            for key, value in pstate.items():
                tensors[f"{_OPTIM_PREFIX}{idx}/{key}"] = torch.as_tensor(value)
        info["optimizer_param_groups"] = state["param_groups"]
    save_checkpoint(path, tensors, json.loads(json.dumps(info)))


def load_model(path: str | Path, device: str | torch.device = "cpu") -> LoadedModel:
    """Read an sc3k checkpoint. Raises CheckpointError on any mismatch."""
    tensors, meta = load_checkpoint(path)
    try:
        cfg = Config.from_dict(meta.get("config"))
    except (ConfigError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: invalid config in metadata: {exc}") from None
    if not cfg.data.is_aligned() and "up_sign" not in meta["config"].get("model", {}):
        # written before the frame's up was read from a recording: an unaligned model's
        # up_axis is no more than the default, so its frame has no known up; the metadata
        # says so too, so a checkpoint written from it (write_gate) keeps none
        cfg.model.up_sign = 0
        meta["config"].setdefault("model", {})["up_sign"] = 0
        meta.setdefault("canonical_up", OLD_UNALIGNED_UP)
    model = KeypointModel(cfg.model)
    expected = model.state_dict()
    weights = {k[len("model/"):]: v for k, v in tensors.items() if k.startswith("model/")}
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not match the '{cfg.model.arch}' architecture "
                              f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    for name, ref in expected.items():
        got = weights[name]
        if got.shape != ref.shape or got.dtype != ref.dtype:
            raise CheckpointError(f"{path}: tensor '{name}' is {got.dtype} {tuple(got.shape)}, "
                                  f"the config needs {ref.dtype} {tuple(ref.shape)}")
        if got.is_floating_point() and not torch.isfinite(got).all():
            raise CheckpointError(f"{path}: tensor '{name}' holds NaN or Inf")
    model.load_state_dict(weights)
    ref_kp = tensors.get("reference_keypoints")
    K = cfg.model.num_keypoints
    if ref_kp is None or tuple(ref_kp.shape) != (K, 3) or not torch.isfinite(ref_kp).all():
        raise CheckpointError(f"{path}: reference keypoints missing or not ({K}, 3) finite")
    optim_state = None
    if "optimizer_param_groups" in meta:
        state: dict = {}
        for key, value in tensors.items():
            if key.startswith(_OPTIM_PREFIX):
                idx, name = key[len(_OPTIM_PREFIX):].split("/", 1)
                state.setdefault(int(idx), {})[name] = value
        optim_state = {"state": state, "param_groups": meta["optimizer_param_groups"]}
    model.to(device).eval()
    return LoadedModel(model, ref_kp.numpy().astype(np.float32), meta, optim_state)
