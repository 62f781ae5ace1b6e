"""Distil the semantic oracle into an RGB backbone: `sem_cnn`, this project's stand-in for the paper's frozen CLIP.

The paper's agents see through a frozen CLIP that already tells a television from a bed; with no
hub download allowed, a backbone has to learn that here, from what the simulator gives for free.
`sem_cnn` is a CNN fitted, on training-split frames of the pretraining domain only (never a
SAPIEN frame), to predict from one RGB frame the `semantic_oracle` map of the same pose: the 7 x 7
fractions of the 19 classes, of each goal category within Done's reach, and the mean depth.
Photometric augmentation (brightness, contrast, per-channel gain, noise) keeps it from keying on
one renderer's exact colours. Frozen afterwards like any backbone; it hands the policy its
predicted oracle map and the hidden features behind it (see `transfer.learn.backbones.SemCNN`).

The weights ship with their provenance (the command, the commit, frames, scores) and a sha256 of
their tensors in the safetensors metadata; `transfer.learn.backbones` refuses a file whose tensors do not
hash to it. Pure parts (`augment`, `oracle_targets`, `distill_loss`) are apart from rendering.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from domains.geometry import Pose
from domains.registry import make_env
from domains.semantic import N_CLASSES
from domains.spec import GOAL_CATEGORIES
from domains.task import EpisodeOptions
from transfer.io import atomic_write_bytes
from transfer.jobs.visual_pretraining import collect_sharded
from transfer.learn.backbones import SemanticOracle, SemCNN, tensors_sha256

HORIZONS = (0, 0, 0, 30, -30)  # mostly level, as agents mostly look; some up and down views
N_NEAR = len(GOAL_CATEGORIES)


@dataclass
class PairSet:
    rgb: np.ndarray  # (N, R, R, 3) uint8
    semantic: np.ndarray  # (N, R, R, 3) uint8 semantic frames of the same poses


def collect(
    domain: str = "pybullet-houses",
    split: str = "train",
    frames: int = 20_000,
    resolution: int = 64,
    seed: int = 0,
    per_house: int = 100,
) -> PairSet:
    """RGB and semantic frames at random free poses (and horizons) of random houses of a split."""
    env = make_env(
        domain,
        split,
        resolution=resolution,
        observation="semantic",
        episodes=EpisodeOptions(episodes_per_house=per_house, min_start_distance=-1.0),
    )
    rng = np.random.default_rng(seed)
    rgb = np.zeros((frames, resolution, resolution, 3), np.uint8)
    sem = np.zeros_like(rgb)
    env.reset(seed=seed)
    try:
        for i in range(frames):
            env.reset()  # a new start in the same house until `per_house` frames, then a new house
            ep = env.episode
            assert ep is not None
            pose = Pose(ep.pose.x, ep.pose.y, ep.pose.heading, int(rng.choice(HORIZONS)))
            rgb[i] = env.sim.render(pose, env.domain.motion.turn_deg).rgb
            sem[i] = env.observe(pose)  # the semantic frame of the same pose
    finally:
        env.close()
    return PairSet(rgb, sem)


def _merge(parts: list[PairSet]) -> PairSet:
    return PairSet(np.concatenate([p.rgb for p in parts]), np.concatenate([p.semantic for p in parts]))


def collect_parallel(
    domain: str, split: str, frames: int, resolution: int, seed: int, workers: int
) -> PairSet:
    """`collect` split over `workers` processes, as seg_cnn's frames are."""
    return collect_sharded(collect, _merge, domain, split, frames, resolution, seed, workers)


def augment(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Photometric jitter of a (B, 3, H, W) batch in [0, 1]: per frame brightness x[0.6, 1.4], contrast
    x[0.7, 1.3] about its mean, a per-channel gain x[0.85, 1.15] (a colour cast), and noise of sd 0.02."""
    b = x.shape[0]

    def u(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(b, *shape, generator=gen)

    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * u(0.7, 1.3, 1, 1, 1) + mean
    x = x * u(0.6, 1.4, 1, 1, 1) * u(0.85, 1.15, 3, 1, 1)
    x = x + 0.02 * torch.randn(x.shape, generator=gen)
    return x.clamp_(0.0, 1.0)


def oracle_targets(semantic: torch.Tensor) -> torch.Tensor:
    """(B, R, R, 3) uint8 semantic frames -> (B, 36, 7, 7): exactly what the semantic_oracle backbone gives."""
    return SemanticOracle()(semantic.permute(0, 3, 1, 2).float().div_(255.0))


def distill_loss(pred_logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Soft-label cross-entropy over the 19 class fractions, BCE on the 16 near-goal fractions and the depth channel."""
    cls_t, near_t, depth_t = target[:, :N_CLASSES], target[:, N_CLASSES : N_CLASSES + N_NEAR], target[:, -1:]
    cls_l, near_l, depth_l = (
        pred_logits[:, :N_CLASSES],
        pred_logits[:, N_CLASSES : N_CLASSES + N_NEAR],
        pred_logits[:, -1:],
    )
    ce = -(cls_t * F.log_softmax(cls_l, dim=1)).sum(1).mean()
    # summed over the channels, like the CE
    near = F.binary_cross_entropy_with_logits(near_l, near_t) * N_NEAR
    depth = F.binary_cross_entropy_with_logits(depth_l, depth_t)
    return ce + near + depth, {
        "ce": float(ce.detach()),
        "near": float(near.detach()),
        "depth": float(depth.detach()),
    }


def evaluate(net: SemCNN, data: PairSet, batch: int = 512) -> dict[str, float]:
    """Scores against the oracle on a frame set: the loss terms, and per-cell goal-presence precision / recall at 0.5."""
    net.eval()
    sums = {"ce": 0.0, "near": 0.0, "depth": 0.0}
    tp = fp = fn = 0.0
    with torch.no_grad():
        for i in range(0, len(data.rgb), batch):
            x = torch.from_numpy(data.rgb[i : i + batch]).permute(0, 3, 1, 2).float().div_(255.0)
            t = oracle_targets(torch.from_numpy(data.semantic[i : i + batch]))
            logits = net.logits(x)
            _, parts = distill_loss(logits, t)
            for k in sums:
                sums[k] += parts[k] * len(x)
            # the goal categories' predicted fractions
            pred = torch.softmax(logits[:, :N_CLASSES], 1)[:, 1 : 1 + N_NEAR]
            p, y = pred >= 0.5, t[:, 1 : 1 + N_NEAR] >= 0.5
            tp, fp, fn = tp + float((p & y).sum()), fp + float((p & ~y).sum()), fn + float((~p & y).sum())
    n = len(data.rgb)
    return {
        **{k: v / n for k, v in sums.items()},
        "goal_precision": tp / max(tp + fp, 1.0),
        "goal_recall": tp / max(tp + fn, 1.0),
    }


def train(
    data: PairSet,
    epochs: int = 10,
    lr: float = 1e-3,
    batch: int = 128,
    seed: int = 0,
    val: PairSet | None = None,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
) -> tuple[SemCNN, list[dict[str, float]]]:
    """Fit SemCNN to the oracle maps of `data` (augmented RGB in, exact oracle map out); returns the frozen net and per-epoch scores."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = SemCNN(trainable=True)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    steps = epochs * ((len(data.rgb) + batch - 1) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    rgb, sem = torch.from_numpy(data.rgb), torch.from_numpy(data.semantic)
    history: list[dict[str, float]] = []
    for epoch in range(epochs):
        net.train()
        t0, total, seen = time.perf_counter(), 0.0, 0
        for idx in torch.randperm(len(rgb), generator=gen).split(batch):
            x = augment(rgb[idx].permute(0, 3, 1, 2).float().div_(255.0), gen)
            loss, _ = distill_loss(net.logits(x), oracle_targets(sem[idx]))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total, seen = total + float(loss.detach()) * len(idx), seen + len(idx)
        row = {"epoch": float(epoch + 1), "train_loss": total / seen, "seconds": time.perf_counter() - t0}
        if val is not None:
            row.update({f"val_{k}": v for k, v in evaluate(net, val).items()})
        history.append(row)
        if on_epoch:
            on_epoch(epoch + 1, row)
    return net.freeze(), history


def _commit() -> str:
    try:
        return (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                cwd=Path(__file__).parents[2],  # the checkout: transfer/jobs/ -> the repository root
                timeout=10,
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def save(net: SemCNN, path: Path, meta: dict) -> Path:
    """The weights as safetensors, the provenance and the tensors' sha256 in its metadata (what loading checks)."""
    from safetensors.torch import save as to_bytes

    tensors = {k: v.contiguous() for k, v in net.state_dict().items()}
    meta = {**meta, "tensors_sha256": tensors_sha256(tensors)}
    return atomic_write_bytes(
        Path(path), to_bytes(tensors, metadata={"transfer": json.dumps(meta, sort_keys=True)})
    )


def distill_backbone(
    out: Path,
    frames: int = 60_000,
    val_frames: int = 3_000,
    epochs: int = 10,
    resolution: int = 64,
    seed: int = 0,
    workers: int = 2,
    domain: str = "pybullet-houses",
    command: str = "",
    log: Callable[[str], None] = lambda s: None,
) -> dict:
    """Collect train-split pairs (val-split ones to score on), fit, save `out`; returns the provenance written."""
    t0 = time.perf_counter()
    data = collect_parallel(domain, "train", frames, resolution, seed, workers)
    val = collect_parallel(domain, "val", val_frames, resolution, seed + 1, workers) if val_frames else None
    log(f"collected {frames} train and {val_frames} val frame pairs in {time.perf_counter() - t0:.0f} s")
    net, history = train(
        data,
        epochs=epochs,
        seed=seed,
        val=val,
        on_epoch=lambda e, r: log(
            f"epoch {e}/{epochs}: " + ", ".join(f"{k} {v:.4f}" for k, v in r.items() if k != "epoch")
        ),
    )
    meta = {
        "backbone": "sem_cnn",
        "domain": domain,
        "split": "train",
        "frames": frames,
        "val_frames": val_frames,
        "resolution": resolution,
        "epochs": epochs,
        "seed": seed,
        "command": command,
        "commit": _commit(),
        "history": history,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    save(net, out, meta)
    return meta
