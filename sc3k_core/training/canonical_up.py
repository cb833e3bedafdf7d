"""The up of a frame learned from unaligned clouds, read from where their cameras were.

A dataset's alignment says which canonical axis is up; a frame learned from a recording (the
consensus over instances, training/consensus.py) has axes of its own, so a gravity prior at
the node (`up_axis`) would put the wrong axis upright. Without labels the recording still
says where up is: its clouds are in the sensor's frame (the camera at the origin), and a
camera over a table looks down on the parts lying on it. So in the model's frame the
direction from each view's object to its camera leans toward the side that is up when the
part rests as it mostly does, and views from below, which a table hides, do not cancel it.

The consensus frame's axes are its template's principal axes (by decreasing extent), and a
part resting on a table has its vertical as one of them as a rule (the bathtubs' and the
airplanes' height is their least extent), so the up is read as a signed axis: the axis the
mean camera direction leans along most, when it leans clearly (at least MIN_LEAN along it and
MIN_DOMINANCE times its lean along any other axis, over at least MIN_VIEWS views); else the
frame has no known up and a gravity prior is not used. On the generated recordings (a
camera 15-75 degrees over the table for 70 % of the views, the rest from any direction) the
mean leans 0.46-0.53 along the true up in the dataset's frame, 0.33-0.46 along the axis read in
trained models' frames, and at most about half that along another axis (docs/RESULTS.md,
"The frame's up").
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

MIN_VIEWS = 20
MIN_LEAN = 0.15
MIN_DOMINANCE = 1.5


class CanonicalUp(NamedTuple):
    """A frame's up as model.up_axis / model.up_sign (sign 0: not known) and the evidence."""

    axis: int
    sign: int
    mean: np.ndarray  # (3,) the mean camera direction in the model's frame
    views: int
    line: str  # what was read, in words (the run's log and the checkpoint's metadata)


def not_known(why: str, mean: np.ndarray | None = None, views: int = 0) -> CanonicalUp:
    """A frame with no known up, and why (mean (3,): the evidence read, if any)."""
    return CanonicalUp(1, 0, np.zeros(3) if mean is None else mean, views,
                       f"canonical up: not known ({why}); the node's up_axis is not used with "
                       "this model")


def camera_directions(model, clouds: np.ndarray, cameras: np.ndarray, device,
                      batch: int = 32) -> np.ndarray:
    """(V, 3) unit directions from each view's object to its camera in the model's canonical
    frame: clouds (V, N, 3) normalised model inputs, cameras (V, 3) each camera in its cloud's
    normalised frame (training/consensus.viewpoints)."""
    d = cameras / np.linalg.norm(cameras, axis=1, keepdims=True).clip(1e-12)
    model.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(clouds), batch):
            Q = model(torch.as_tensor(clouds[i:i + batch], device=device)).rotation
            dq = torch.as_tensor(d[i:i + batch], dtype=Q.dtype, device=device)[:, None] @ Q
            out.append(dq[:, 0].double().cpu().numpy())
    return np.concatenate(out) if out else np.zeros((0, 3))


def read_up(directions: np.ndarray) -> CanonicalUp:
    """The signed canonical axis the camera directions (V, 3) lean along (see the module
    docstring), or sign 0 when they do not lean clearly along one."""
    # a view whose rotation was not finite says nothing of where its camera was
    directions = np.asarray(directions, np.float64).reshape(-1, 3)
    directions = directions[np.isfinite(directions).all(1)]
    views = len(directions)
    mean = directions.mean(0) if views else np.zeros(3)
    lean = np.abs(mean)
    axis = int(lean.argmax())
    other = float(np.delete(lean, axis).max())
    said = ", ".join(f"{v:+.2f}" for v in mean)
    evidence = f"the mean direction to the camera over {views} views, in the model's frame, " \
        f"is ({said})"
    if views < MIN_VIEWS or lean[axis] < MIN_LEAN or lean[axis] < MIN_DOMINANCE * other:
        why = f"fewer than {MIN_VIEWS} views" if views < MIN_VIEWS else \
            f"it leans along no axis clearly (at least {MIN_LEAN} along one and " \
            f"{MIN_DOMINANCE} times any other)"
        return not_known(f"{evidence}: {why}", mean, views)
    sign = 1 if mean[axis] > 0 else -1
    name = ("+" if sign > 0 else "-") + "xyz"[axis]
    return CanonicalUp(axis, sign, mean, views,
                       f"canonical up: {name} ({evidence}: the cameras look down on the "
                       "parts); the node's up_axis puts it along gravity")
