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
hash to it. Pure parts (`augment`, `oracle_targets`, `distill_loss`) are apart from rendering; the
fitting loop, the frame sharding and the safetensors writing are `transfer.jobs.fitting`'s, shared with seg_cnn.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from domains.registry import make_env
from domains.semantic import N_CLASSES
from domains.spec import GOAL_CATEGORIES
from domains.task import EpisodeOptions
from transfer.jobs import fitting
from transfer.learn.backbones import SemanticOracle, SemCNN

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
    rgb = np.zeros((frames, resolution, resolution, 3), np.uint8)
    sem = np.zeros_like(rgb)
    try:
        for i, _, pose in fitting.views(env, frames, seed):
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
    return fitting.collect_sharded(collect, _merge, domain, split, frames, resolution, seed, workers)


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

    def sums(rows: slice) -> dict[str, float]:
        x = fitting.as_input(torch.from_numpy(data.rgb[rows]))
        t = oracle_targets(torch.from_numpy(data.semantic[rows]))
        logits = net.logits(x)
        _, parts = distill_loss(logits, t)
        # the goal categories' predicted fractions
        pred = torch.softmax(logits[:, :N_CLASSES], 1)[:, 1 : 1 + N_NEAR]
        return {
            **{k: v * len(x) for k, v in parts.items()},
            **fitting.confusion(pred >= 0.5, t[:, 1 : 1 + N_NEAR] >= 0.5),
        }

    totals = fitting.held_out_sums(net, len(data.rgb), batch, sums)
    n = len(data.rgb)
    precision, recall = fitting.precision_recall(totals)
    return {
        **{k: totals[k] / n for k in ("ce", "near", "depth")},
        "goal_precision": precision,
        "goal_recall": recall,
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
    gen = fitting.seeded(seed)  # before the net, which initialises from torch's global generator
    net = SemCNN(trainable=True)
    rgb, sem = torch.from_numpy(data.rgb), torch.from_numpy(data.semantic)

    def loss(idx: torch.Tensor) -> torch.Tensor:
        x = augment(fitting.as_input(rgb[idx]), gen)  # its draws follow the epoch's permutation
        return distill_loss(net.logits(x), oracle_targets(sem[idx]))[0]

    history = fitting.fit(
        net,
        net.parameters(),
        len(rgb),
        loss,
        gen,
        fitting.FitSettings(epochs, lr, batch, "train_loss"),
        schedule=lambda opt, steps: torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=lr, total_steps=steps, pct_start=0.1
        ),
        score=None if val is None else lambda: evaluate(net, val),
        on_epoch=on_epoch,
    )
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
    return fitting.save_weights(net, path, meta, hashed=True)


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
    data, val = fitting.collect_splits(collect, _merge, domain, frames, val_frames, resolution, seed, workers)
    log(f"collected {frames} train and {val_frames} val frame pairs in {time.perf_counter() - t0:.0f} s")
    net, history = train(data, epochs=epochs, seed=seed, val=val, on_epoch=fitting.epoch_logger(epochs, log))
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
