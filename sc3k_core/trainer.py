"""Self-supervised SC3K training: rotation pairs, the paper's losses, safe checkpoints.

Single process or torchrun (DistributedDataParallel; gloo on CPU, nccl on CUDA); only rank 0
writes. ``out_dir`` receives last.safetensors (every epoch, with optimiser state), best.safetensors
(lowest validation loss) and log.jsonl (one line per epoch with every loss term).
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler
from tqdm import tqdm

from .augment import augment_view
import torch.nn.functional as F

from .canonical import aligned_template, fit_template
from .checkpoint import CheckpointError
from .config import Config
from .data import CloudRecord, load_records
from .device import DeviceError, resolve_device
from .geometry import random_rotations, small_rotations
from .losses import sc3k_loss  # noqa: F401  (pair_loss wraps it)
from .model import KeypointModel
from .model_io import load_model, save_model
from .preprocess import decimate, normalization_of


# The best checkpoint is the one with the lowest validation SC3K loss (the paper's terms). The
# frame head's cross-entropy is left out: it overfits early (train 0.2 vs val 1.1 on the
# bathtubs) and would otherwise pick an early epoch whose keypoints are worse.
SELECTION = "val_sc3k_loss"


class TrainingError(RuntimeError):
    """Training cannot go on; the message says why."""


def prepare_clouds(records: list[CloudRecord], num_points: int, seed: int) -> np.ndarray:
    """Records -> (R, num_points, 3) float32 clouds, FPS-decimated, centred, unit sphere."""
    rng = np.random.default_rng(seed)
    out = []
    for rec in records:
        pts = decimate(rec.points, num_points, "fps", rng)
        out.append(normalization_of(pts).apply(pts))
    return np.stack(out)


class RotationPairs(Dataset):
    """Item i of epoch e: two augmented views of cloud i, deterministic in (seed, e, i).

    Returns view_a, view_b: (N, 3); R_a, R_b: (3, 3); J_a, J_b: (3, 3) canonical-frame jitter.
    """

    def __init__(self, clouds: np.ndarray, cfg: Config, seed: int, jitter: bool = True):
        self.clouds, self.cfg, self.seed, self.epoch = clouds, cfg, seed, 0
        self.jitter = jitter

    def __len__(self) -> int:
        return len(self.clouds)

    def __getitem__(self, i: int):
        a = self.cfg.augment
        rng = np.random.default_rng([self.seed, self.epoch, i])
        R = random_rotations(2, a.rotation, rng, a.up_axis, a.elevation_deg)
        views = []
        for r in R:
            noisy = rng.random() < a.noise_prob
            views.append(augment_view(
                self.clouds[i], r, rng, self.cfg.model.num_points,
                noise_sigma=a.noise_sigma if noisy else 0.0,
                partial=rng.random() < a.partial_prob,
                decimate_to=int(rng.integers(a.decimate_min_points, self.cfg.model.num_points))
                if rng.random() < a.decimate_prob else 0))
        J = small_rotations(2, a.canon_jitter_deg if self.jitter else 0.0, rng)
        f = lambda x: torch.as_tensor(np.asarray(x, np.float32))  # noqa: E731
        return f(views[0]), f(views[1]), f(R[0]), f(R[1]), f(J[0]), f(J[1])


def _reference_keypoints(model: KeypointModel, clouds: np.ndarray, device, limit: int = 128
                         ) -> np.ndarray:
    """Mean keypoints of the model on canonical-pose clouds, (K, 3): the pose reference."""
    model.eval()
    with torch.inference_mode():
        out = [model(torch.as_tensor(clouds[i:i + 32], device=device)).keypoints
               for i in range(0, min(len(clouds), limit), 32)]
    return torch.cat(out).mean(0).cpu().numpy()


def _split_records(cfg: Config, limit_train: int, limit_val: int):
    d = cfg.data
    if d.source == "keypointnet":
        train = load_records(d.source, d.root, d.train_split, d.category, limit=limit_train)
        val = load_records(d.source, d.root, d.val_split, d.category, limit=limit_val)
        return train, val
    records = load_records(d.source, d.root, topic=d.bag_topic)
    n_val = max(1, int(round(len(records) * d.val_fraction))) if len(records) > 1 else 0
    train, val = records[n_val:] or records, records[:n_val] or records
    return train[:limit_train or None], val[:limit_val or None]


def train(cfg: Config, resume: bool = False, show_progress: bool = True) -> Path:
    """Run training; returns the path of the best checkpoint."""
    t = cfg.train
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    try:
        device = resolve_device(t.device)
    except DeviceError as exc:
        raise TrainingError(str(exc)) from None
    if distributed:
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend)
        rank, world = dist.get_rank(), dist.get_world_size()
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(device)
    else:
        rank, world = 0, 1
    if t.threads > 0:
        torch.set_num_threads(t.threads)
    torch.manual_seed(t.seed + rank)
    out_dir = Path(t.out_dir)
    last_path, best_path, log_path = (out_dir / "last.safetensors", out_dir / "best.safetensors",
                                      out_dir / "log.jsonl")
    if rank == 0 and out_dir.is_dir():
        # Temporary files of a write that a crash interrupted; the checkpoints beside them are
        # complete (writes are atomic renames).
        for stale in out_dir.glob(".*.tmp"):
            stale.unlink(missing_ok=True)
    try:
        train_recs, val_recs = _split_records(cfg, t.max_train_samples, t.max_val_samples)
        train_clouds = prepare_clouds(train_recs, cfg.model.num_points, t.seed)
        val_clouds = prepare_clouds(val_recs, cfg.model.num_points, t.seed + 1)
        model = KeypointModel(cfg.model)
        start_epoch, best_val = 0, math.inf
        optimizer = torch.optim.Adam(model.parameters(), lr=t.lr)
        if resume and last_path.is_file():
            model, _, meta, optim_state = load_model(last_path)
            optimizer = torch.optim.Adam(model.parameters(), lr=t.lr)
            if optim_state is not None:
                optimizer.load_state_dict(optim_state)
            start_epoch = int(meta.get("epoch", 0))
            same_metric = meta.get("selection") == SELECTION
            best_val = float(meta.get("best_val_loss", math.inf)) if same_metric else math.inf
            if rank == 0 and log_path.is_file():
                kept = [line for line in log_path.read_text().splitlines()
                        if line.strip() and json.loads(line).get("epoch", 0) <= start_epoch]
                log_path.write_text("".join(line + "\n" for line in kept))
            if rank == 0:
                print(f"resuming from {last_path} after epoch {start_epoch}", flush=True)
        elif cfg.model.canonicalizer == "pca_learned":
            if not cfg.data.aligned:
                raise TrainingError("model.canonicalizer=pca_learned learns the training set's "
                                    "canonical pose; with data.aligned=false use pca_template")
            model.template.copy_(torch.from_numpy(
                aligned_template(train_clouds, cfg.model.template_points, t.seed)))
        elif cfg.model.canonicalizer == "pca_template":
            template = fit_template(list(train_clouds), cfg.model.template_points,
                                    score_points=cfg.model.score_points,
                                    icp_iters=cfg.model.icp_iters, seed=t.seed)
            model.template.copy_(torch.from_numpy(template))
        model.to(device)
        for st in optimizer.state.values():
            for k, v in st.items():
                if torch.is_tensor(v) and k != "step":
                    st[k] = v.to(device)
        net = torch.nn.parallel.DistributedDataParallel(model) if distributed else model
        train_set = RotationPairs(train_clouds, cfg, t.seed)
        val_set = RotationPairs(val_clouds, cfg, t.seed + 10_000, jitter=False)
        if distributed:
            sampler = DistributedSampler(train_set, world, rank, shuffle=True, seed=t.seed)
        else:
            sampler = RandomSampler(train_set, generator=torch.Generator().manual_seed(t.seed))
        bs = max(1, t.batch_size // world)
        loader = DataLoader(train_set, batch_size=bs, sampler=sampler,
                            drop_last=len(train_set) > bs)
        val_loader = DataLoader(val_set, batch_size=bs,
                                sampler=DistributedSampler(val_set, world, rank, shuffle=False)
                                if distributed else None)
        started = time.monotonic()
        bad_streak = 0
        epoch = start_epoch
        for epoch in range(start_epoch + 1, t.epochs + 1):
            train_set.epoch = epoch
            if distributed:
                sampler.set_epoch(epoch)
            elif isinstance(sampler, RandomSampler):
                sampler.generator.manual_seed(t.seed * 1000 + epoch)
            net.train()
            sums: dict[str, float] = {}
            steps, skipped = 0, 0
            bar = tqdm(loader, desc=f"epoch {epoch}/{t.epochs}", disable=not show_progress
                       or rank != 0, leave=False, dynamic_ncols=True)
            for batch in bar:
                va, vb, Ra, Rb, Ja, Jb = (x.to(device) for x in batch)
                if not (torch.isfinite(va).all() and torch.isfinite(vb).all()):
                    skipped += 1
                    bad_streak += 1
                    _check_bad(bad_streak, t.max_bad_steps)
                    continue
                oa, ob = net(va, Ja, Ra, True), net(vb, Jb, Rb, True)
                loss = pair_loss(oa, ob, Ra, Rb, cfg)
                optimizer.zero_grad(set_to_none=True)
                finite = torch.isfinite(loss.total)
                if finite:
                    loss.total.backward()
                    finite = all(p.grad is None or torch.isfinite(p.grad).all()
                                 for p in model.parameters())
                if distributed:  # every rank must agree to step or skip together
                    flag = torch.tensor([float(finite)], device=device)
                    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
                    finite = bool(flag.item())
                if not finite:
                    skipped += 1
                    bad_streak += 1
                    optimizer.zero_grad(set_to_none=True)
                    _check_bad(bad_streak, t.max_bad_steps)
                    continue
                bad_streak = 0
                optimizer.step()
                steps += 1
                for k, v in [("total", loss.total)] + list(loss.terms.items()):
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                bar.set_postfix({k: f"{sums[k] / steps:.3f}" for k in ("total", "shape", "con",
                                                                        "pose")})
            train_terms = {k: v / max(steps, 1) for k, v in sums.items()}
            val_terms = _validate(net, model, val_loader, val_set, epoch, cfg, device, distributed)
            elapsed = time.monotonic() - started
            if rank == 0:
                score = val_terms["sc3k"]
                improved = score < best_val
                best_val = min(best_val, score)
                record = {"epoch": epoch, "train": train_terms, "val": val_terms,
                          "skipped_steps": skipped, "seconds": round(elapsed, 1)}
                out_dir.mkdir(parents=True, exist_ok=True)
                ref = _reference_keypoints(model, train_clouds, device)
                meta = {"epoch": epoch, "best_val_loss": best_val, "selection": SELECTION,
                        "val": val_terms,
                        "train": train_terms, "data": _data_meta(cfg, train_recs, val_recs)}
                if improved:
                    save_model(best_path, model, cfg, ref, dict(meta, best_epoch=epoch))
                save_model(last_path, model, cfg, ref, meta, optimizer)
                # Logged after the checkpoint, so the log never runs ahead of what a resume
                # continues from.
                with open(log_path, "a") as f:
                    f.write(json.dumps(record) + "\n")
                if show_progress:
                    print(f"epoch {epoch}: train {train_terms.get('total', float('nan')):.4f} "
                          f"val {val_terms['total']:.4f} con {val_terms['con']:.4f} "
                          f"pose {val_terms['pose']:.4f}{' *' if improved else ''} "
                          f"({elapsed:.0f}s)", flush=True)
            if t.max_minutes and elapsed > 60 * t.max_minutes:
                break
        if rank == 0 and not best_path.is_file() and last_path.is_file():
            raise TrainingError(f"no best checkpoint was written in {out_dir}")
        _finalise_reference(best_path, cfg, train_recs, train_clouds, device, rank)
        return best_path
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()


def pair_loss(oa, ob, Ra, Rb, cfg: Config):
    """SC3K loss of a rotation pair of ModelOutputs, plus the frame head's cross-entropy
    (pca_learned)."""
    loss = sc3k_loss(oa.net_keypoints, oa.net_points, ob.net_keypoints, ob.net_points,
                     oa.keypoints, ob.keypoints, Ra, Rb, cfg.loss)
    if oa.frame_logits is None or oa.frame_target is None:
        return loss
    ce = F.cross_entropy(oa.frame_logits, oa.frame_target) + \
        F.cross_entropy(ob.frame_logits, ob.frame_target)
    terms = dict(loss.terms, frame=ce)
    return type(loss)(loss.total + cfg.loss.w_frame * ce, terms)


def _check_bad(streak: int, limit: int) -> None:
    if streak >= limit:
        raise TrainingError(f"{streak} consecutive training steps had non-finite inputs, losses "
                            "or gradients; stopping (check the data and learning rate)")


@torch.no_grad()
def _validate(net, model, loader, dataset, epoch, cfg, device, distributed) -> dict:
    net.eval()
    dataset.epoch = 0  # the same validation pairs every epoch
    sums, count = {}, 0
    for batch in loader:
        va, vb, Ra, Rb, Ja, Jb = (x.to(device) for x in batch)
        keep = torch.isfinite(va).all(2).all(1) & torch.isfinite(vb).all(2).all(1)
        if not keep.all():  # non-finite views are skipped here as in training
            va, vb, Ra, Rb = va[keep], vb[keep], Ra[keep], Rb[keep]
            if len(va) == 0:
                continue
        # No teacher forcing: the validation loss scores the pipeline as it runs at inference.
        oa, ob = model(va, None, Ra), model(vb, None, Rb)
        loss = pair_loss(oa, ob, Ra, Rb, cfg)
        if oa.frame_logits is not None:
            acc = ((oa.frame_logits.argmax(1) == oa.frame_target).float().mean()
                   + (ob.frame_logits.argmax(1) == ob.frame_target).float().mean()) / 2
            loss.terms["frame_acc"] = acc
        n = va.shape[0]
        for k, v in [("total", loss.total)] + list(loss.terms.items()):
            sums[k] = sums.get(k, 0.0) + float(v) * n
        count += n
    keys = sorted(set(sums) | {"total", "sep", "shape", "vol", "ovr", "con", "pose"})
    vec = torch.tensor([sums.get(k, 0.0) for k in keys] + [count], dtype=torch.float64,
                       device=device)
    if distributed:
        dist.all_reduce(vec)
    if vec[-1] == 0:  # every validation view was non-finite
        out = {k: float("nan") for k in keys}
    else:
        out = {k: float(vec[i] / vec[-1]) for i, k in enumerate(keys)}
    out["sc3k"] = out["total"] - cfg.loss.w_frame * out.get("frame", 0.0)
    return out


def _data_meta(cfg: Config, train_recs, val_recs) -> dict:
    return {"source": cfg.data.source, "root": str(cfg.data.root), "category": cfg.data.category,
            "train_clouds": len(train_recs), "val_clouds": len(val_recs)}


def _finalise_reference(best_path: Path, cfg: Config, train_recs, train_clouds, device,
                        rank: int) -> None:
    """Store the pose reference in the best checkpoint: the model's mean keypoints over the
    canonical-pose training clouds, or its keypoints on data.reference_cloud when given."""
    if rank != 0:
        return
    try:
        model, _, meta, _ = load_model(best_path, device)
    except CheckpointError as exc:
        raise TrainingError(str(exc)) from None
    ref_name = cfg.data.reference_cloud
    if ref_name:
        matches = [i for i, r in enumerate(train_recs) if r.name == ref_name
                   or Path(r.name).stem == Path(ref_name).stem]
        if matches:
            clouds = train_clouds[matches[:1]]
        else:
            from .data import read_cloud_file
            pts = decimate(read_cloud_file(ref_name), cfg.model.num_points, "fps")
            clouds = normalization_of(pts).apply(pts)[None]
        meta["reference"] = f"keypoints on reference cloud {ref_name}"
    else:
        clouds = train_clouds
        meta["reference"] = f"mean keypoints over {len(train_clouds)} canonical training clouds"
    ref = _reference_keypoints(model, clouds, device, limit=len(clouds))
    meta.pop("format", None), meta.pop("format_version", None), meta.pop("tensor_sha256", None)
    save_model(best_path, model, Config.from_dict(meta["config"]), ref, meta)
