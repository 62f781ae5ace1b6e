"""Pretrain a small CNN backbone on the pretraining domain's own segmentation: `seg_cnn`.

Why: the paper's agents see through a frozen CLIP, which already tells a television from a
bed. A frozen *random* CNN does not: a supervised probe (probes/feature_probe.py: is the
goal seen and in reach, from one frame, through the policy's own encoder path) scores 0.65
balanced accuracy on val houses, where this backbone scores 0.755; and PPO on the random CNN
never got past calling Done at once (README, "Learning, measured").
With no hub download allowed, the stand-in for CLIP is a CNN taught, from the simulator's
segmentation, which of the 16 goal categories covers each cell of the 7 x 7 map the policy
reads. It is trained once on training-split houses only, then frozen like any backbone.

Pure parts (`cell_targets`) are separate from the ones that render or train; the fitting loop,
the frame sharding and the safetensors writing are `transfer.jobs.fitting`'s, shared with sem_cnn.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from domains.registry import make_env
from domains.sim import relabel
from domains.spec import GOAL_CATEGORIES
from domains.task import EpisodeOptions
from transfer.jobs import fitting
from transfer.learn.backbones import RANDOM_CNN_SEED, SmallCNN

GRID = 7  # the policy's map is 7 x 7 whatever the frame size


@dataclass
class FrameSet:
    frames: np.ndarray  # (N, R, R, 3) uint8
    targets: np.ndarray  # (N, K, 7, 7) float32: fraction of each cell covered by category k
    goals: np.ndarray  # (N,) the episode goal drawn with each frame (for probes)


def cell_targets(
    ids: np.ndarray, category_of: dict[int, int], n_categories: int, grid: int = GRID
) -> np.ndarray:
    """(R, R) object ids (-1: none) -> (K, grid, grid) fraction of each cell's pixels of category k.

    Cells are adaptive-average-pool bins of the segmentation. They approximate, not equal, the
    pixels feature cell (i, j) sees: SmallCNN pools a 16 x 16 map (64 px frames) into 7 x 7
    overlapping bins, and its receptive field is wider still; at 128 px a target cell is about
    19 px wide where a feature bin spans 24-32 px.
    """
    cats = relabel(ids, category_of)  # furniture, distractors and no object: -1, in no channel
    onehot = torch.from_numpy(np.stack([cats == k for k in range(n_categories)]).astype(np.float32))
    return F.adaptive_avg_pool2d(onehot[None], (grid, grid))[0].numpy()


def collect(
    domain: str = "pybullet-houses",
    split: str = "train",
    frames: int = 20_000,
    resolution: int = 64,
    seed: int = 0,
    per_house: int = 200,
    progress: Callable[[int], None] | None = None,
) -> FrameSet:
    """Frames at random free poses of random houses of a split, each with its category targets."""
    env = make_env(
        domain,
        split,
        resolution=resolution,
        episodes=EpisodeOptions(episodes_per_house=per_house, min_start_distance=-1.0),
    )
    categories = {name: k for k, name in enumerate(GOAL_CATEGORIES)}
    rgb = np.zeros((frames, resolution, resolution, 3), np.uint8)
    targets = np.zeros((frames, len(GOAL_CATEGORIES), GRID, GRID), np.float32)
    goals = np.zeros(frames, np.int64)
    turn = env.domain.motion.turn_deg
    try:
        for i, ep, pose in fitting.views(env, frames, seed):
            category_of = {
                inst.object_id: categories[c]
                for c, insts in env.scene.instances.items()
                if c in categories
                for inst in insts
            }
            rgb[i] = env.sim.render(pose, turn).rgb
            targets[i] = cell_targets(env.sim.segment(pose, turn), category_of, len(GOAL_CATEGORIES))
            goals[i] = GOAL_CATEGORIES.index(ep.goal)
            if progress and (i + 1) % 1000 == 0:
                progress(i + 1)
    finally:
        env.close()
    return FrameSet(rgb, targets, goals)


class SegHead(nn.Module):
    """The pretraining task's head: a 1 x 1 conv from the backbone's map to K category logits a cell."""

    def __init__(self, channels: int, n_categories: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, n_categories, 1)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        return self.conv(feats)


def evaluate(net: SmallCNN, head: SegHead, data: FrameSet, batch: int = 512) -> dict[str, float]:
    """Cell-level scores on a frame set: BCE, and per-cell presence precision / recall at 0.5."""

    def sums(rows: slice) -> dict[str, float]:
        y = torch.from_numpy(data.targets[rows])
        logits = head(net(fitting.as_input(torch.from_numpy(data.frames[rows]))))
        bce = float(F.binary_cross_entropy_with_logits(logits, y, reduction="sum"))
        return {"bce": bce, **fitting.confusion(logits > 0, y >= 0.5)}

    totals = fitting.held_out_sums(net, len(data.frames), batch, sums)
    precision, recall = fitting.precision_recall(totals)
    return {"bce": totals["bce"] / data.targets.size, "precision": precision, "recall": recall}


def train(
    data: FrameSet,
    epochs: int = 8,
    lr: float = 1e-3,
    batch: int = 128,
    seed: int = 0,
    val: FrameSet | None = None,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
) -> tuple[SmallCNN, list[dict[str, float]]]:
    """Fit SmallCNN + SegHead to the cell targets (soft-label BCE); returns the backbone and per-epoch scores."""
    gen = fitting.seeded(seed)  # before the head, which initialises from torch's global generator
    net = SmallCNN(trainable=True, generator=torch.Generator().manual_seed(RANDOM_CNN_SEED + seed))
    head = SegHead(net.out_channels, data.targets.shape[1])
    frames, targets = torch.from_numpy(data.frames), torch.from_numpy(data.targets)

    def loss(idx: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(head(net(fitting.as_input(frames[idx]))), targets[idx])

    history = fitting.fit(
        net,
        [*net.parameters(), *head.parameters()],
        len(frames),
        loss,
        gen,
        fitting.FitSettings(epochs, lr, batch, "train_bce"),
        score=None if val is None else lambda: evaluate(net, head, val),
        on_epoch=on_epoch,
    )
    return net.freeze(), history


def save(net: SmallCNN, path: Path, meta: dict) -> Path:
    """The backbone's weights as safetensors (keys as `SmallCNN.state_dict()`), its provenance as metadata
    (no tensors' sha256: seg_cnn's loading does not check one)."""
    return fitting.save_weights(net, path, meta)


def _merge(parts: list[FrameSet]) -> FrameSet:
    return FrameSet(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("frames", "targets", "goals")))


def pretrain_backbone(
    out: Path,
    frames: int = 24_000,
    val_frames: int = 2_000,
    epochs: int = 8,
    resolution: int = 64,
    seed: int = 0,
    workers: int = 2,
    domain: str = "pybullet-houses",
    log: Callable[[str], None] = lambda s: None,
) -> dict:
    """Collect train-split frames (and val-split ones to score on), fit, save `out`; returns the provenance written."""
    t0 = time.perf_counter()
    data, val = fitting.collect_splits(collect, _merge, domain, frames, val_frames, resolution, seed, workers)
    log(f"collected {frames} train and {val_frames} val frames in {time.perf_counter() - t0:.0f} s")
    net, history = train(data, epochs=epochs, seed=seed, val=val, on_epoch=fitting.epoch_logger(epochs, log))
    meta = {
        "domain": domain,
        "split": "train",
        "frames": frames,
        "resolution": resolution,
        "epochs": epochs,
        "seed": seed,
        "categories": list(GOAL_CATEGORIES),
        "history": history,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    save(net, out, meta)
    return meta
