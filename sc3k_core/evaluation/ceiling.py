"""The ceiling of a frame hypothesis family (sc3k-eval --ceiling): how good the best of its
hypotheses is, after the same ICP refinement the pipeline runs, on the evaluation's views.
No scorer can beat it, so it says whether a family is worth building before any training.

Families: `pca24`, the 24 signed permutations of the view's principal frame (pca_learned's
candidates); `pca_grid<G>`, the principal frame times grid_learned's cells (24 x local grid);
`fib<n>`, n super-Fibonacci rotations of SO(3) (anchors that ignore the cloud); `ico60`, the
icosahedral group's 60 rotations. Errors: the best hypothesis' canonical frame against the
view's true one, modulo the object's self-symmetries (degrees); "raw" before ICP, "icp" after
(ICP against the checkpoint's template, 3 steps on 256 points, as the canonicalisers run it;
skipped for families over ICP_MAX hypotheses, whose raw figure is then both).
"""
from __future__ import annotations

import itertools

import numpy as np
import torch

from sc3k_core.evaluation.evaluate import condition_views, EvalObject
from sc3k_core.evaluation.metrics import with_identity
from sc3k_core.geometry import octahedral_grid, quaternion_to_matrix, super_fibonacci_rotations
from sc3k_core.inference.canonical import candidate_frames, icp_refine, principal_frames
from sc3k_core.preprocess import model_input, prepare_cloud


FAMILIES = ("pca24", "pca_grid1200", "ico60", "fib288", "fib1152", "fib4608")
ICP_MAX = 2000


def icosahedral_rotations() -> np.ndarray:
    """The 60 rotations of the icosahedral group, (60, 3, 3)."""
    g = (1.0 + 5.0 ** 0.5) / 2.0
    qs = [np.array(v) / 2.0 for v in itertools.product((1, -1), repeat=4)]
    qs += [s * np.eye(4)[i] for i in range(4) for s in (1, -1)]
    even = [p for p in itertools.permutations(range(4))
            if sum(p[i] > p[j] for i in range(4) for j in range(i + 1, 4)) % 2 == 0]
    for p in even:
        for signs in itertools.product((1, -1), repeat=3):
            v = np.array([0.5 * signs[0], g / 2 * signs[1], 1 / (2 * g) * signs[2], 0.0])
            q = np.zeros(4)
            q[list(p)] = v
            qs.append(q)
    Q = np.array(qs)
    Q *= np.sign(Q[:, [0]] + 1e-9 * Q[:, [1]] + 1e-12 * Q[:, [2]])  # q and -q: one rotation
    return quaternion_to_matrix(np.unique(np.round(Q, 9), axis=0))


def hypotheses(family: str, x: torch.Tensor) -> torch.Tensor:
    """The family's frames (H, 3, 3) for one centred unit cloud x (N, 3)."""
    if family == "pca24":
        return candidate_frames(x[None])[0]
    if family.startswith("pca_grid"):
        O, L = octahedral_grid(1152)
        grid = torch.from_numpy((O[:, None] @ L[None]).reshape(-1, 3, 3)).to(x)
        return principal_frames(x[None])[0] @ grid
    if family == "ico60":
        return torch.from_numpy(icosahedral_rotations()).to(x)
    if family.startswith("fib"):
        return torch.from_numpy(super_fibonacci_rotations(int(family[3:]))).to(x)
    raise ValueError(f"unknown frame family '{family}' (use one of {', '.join(FAMILIES)})")


def _errors(frames: np.ndarray, R: np.ndarray, turns: np.ndarray) -> np.ndarray:
    """(H,) angle (deg) of each frame (H, 3, 3) to the true frame R modulo the turns."""
    best = np.full(len(frames), np.inf)
    for S in turns:
        cos = (np.einsum("hij,ij->h", frames, R @ S) - 1.0) / 2.0
        best = np.minimum(best, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return best


def family_ceilings(template: torch.Tensor, objects: list[EvalObject], conditions: list,
                    n_views: int, seed: int, families=FAMILIES, up_axis: int = 1) -> dict:
    """condition -> family -> {raw / icp: median deg, within 5 / 10 %} of the best hypothesis
    per view."""
    out = {}
    for cond in conditions:
        views, R = condition_views(objects, cond, n_views, seed, up_axis)
        best = {f: [] for f in families}
        for v, (view, Rv) in enumerate(zip(views, R)):
            turns = with_identity([objects[v // n_views].turns])[0]
            pts = model_input(prepare_cloud(view), 2048, "random_fps",
                              np.random.default_rng(seed)).points
            x = torch.from_numpy(pts) - torch.from_numpy(pts).mean(0)
            x = x / x.norm(dim=1).amax()
            for f in families:
                H = hypotheses(f, x)
                raw = _errors(H.double().numpy(), Rv, turns).min()
                if len(H) <= ICP_MAX:
                    with torch.inference_mode():
                        Q = icp_refine(x[None].expand(len(H), -1, -1), H, template, 256, 3)
                    refined = _errors(Q.double().numpy(), Rv, turns).min()
                else:
                    refined = raw
                best[f].append((raw, refined))
        out[cond.name] = {f: _summary(np.array(b)) for f, b in best.items()}
    return out


def _summary(b: np.ndarray) -> dict:
    return {"views": int(len(b)),
            **{f"{k}_median_deg": float(np.median(b[:, i])) for i, k in enumerate(("raw", "icp"))},
            **{f"{k}_within_{d}": 100.0 * float(np.mean(b[:, i] <= d))
               for i, k in enumerate(("raw", "icp")) for d in (5, 10)}}


def ceiling_table(ceilings: dict) -> str:
    """Markdown: one row per family, within 10 deg (raw / after ICP) per condition."""
    conds = list(ceilings)
    fams = list(next(iter(ceilings.values())))
    heads = [f"{c}: within 10 raw / ICP %, median ICP deg" for c in conds]
    lines = ["| family | hypotheses | " + " | ".join(heads) + " |",
             "|---|---|" + "---|" * len(conds)]
    sizes = {"pca24": 24, "pca_grid1200": 1200, "ico60": 60}
    for f in fams:
        n = sizes.get(f, int(f[3:]) if f.startswith("fib") else 0)
        cells = [f"{ceilings[c][f]['raw_within_10']:.1f} / {ceilings[c][f]['icp_within_10']:.1f}"
                 f", {ceilings[c][f]['icp_median_deg']:.1f}" for c in conds]
        lines.append(f"| {f} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
