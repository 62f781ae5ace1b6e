"""Pretrain a small CNN backbone on the pretraining domain's own segmentation: `seg_cnn`.

Why: the paper's agents see through a frozen CLIP, which already tells a television from a
bed. A frozen *random* CNN does not: a supervised probe (probes/feature_probe.py: is the
goal seen and in reach, from one frame, through the policy's own encoder path) scores 0.65
balanced accuracy on val houses, where this backbone scores 0.755; and PPO on the random CNN
never got past calling Done at once (README, "Learning, measured").
With no hub download allowed, the stand-in for CLIP is a CNN taught, from the simulator's
segmentation, which of the 16 goal categories covers each cell of the 7 x 7 map the policy
reads. It is trained once on training-split houses only, then frozen like any backbone.

Pure parts (`cell_targets`) are separate from the ones that render or train.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from domains.geometry import Pose
from domains.registry import make_env
from domains.sim import relabel
from domains.spec import GOAL_CATEGORIES
from domains.task import EpisodeOptions
from transfer.io import atomic_write_bytes
from transfer.learn.backbones import RANDOM_CNN_SEED, SmallCNN

T = TypeVar("T")
GRID = 7  # the policy's map is 7 x 7 whatever the frame size
HORIZONS = (0, 0, 0, 30, -30)  # mostly level, as agents mostly look; some up and down views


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
    rng = np.random.default_rng(seed)
    rgb = np.zeros((frames, resolution, resolution, 3), np.uint8)
    targets = np.zeros((frames, len(GOAL_CATEGORIES), GRID, GRID), np.float32)
    goals = np.zeros(frames, np.int64)
    env.reset(seed=seed)
    turn = env.domain.motion.turn_deg
    try:
        for i in range(frames):
            env.reset()  # a new start in the same house until `per_house` frames, then a new house
            ep, scene = env.episode, env.scene
            pose = Pose(ep.pose.x, ep.pose.y, ep.pose.heading, int(rng.choice(HORIZONS)))
            category_of = {
                inst.object_id: categories[c]
                for c, insts in scene.instances.items()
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


def _batches(n: int, size: int, gen: torch.Generator) -> list[torch.Tensor]:
    return list(torch.randperm(n, generator=gen).split(size))


def evaluate(net: SmallCNN, head: SegHead, data: FrameSet, batch: int = 512) -> dict[str, float]:
    """Cell-level scores on a frame set: BCE, and per-cell presence precision / recall at 0.5."""
    net.eval()
    tp = fp = fn = 0.0
    loss = 0.0
    with torch.no_grad():
        for i in range(0, len(data.frames), batch):
            x = torch.from_numpy(data.frames[i : i + batch]).permute(0, 3, 1, 2).float().div_(255.0)
            y = torch.from_numpy(data.targets[i : i + batch])
            logits = head(net(x))
            loss += float(F.binary_cross_entropy_with_logits(logits, y, reduction="sum"))
            pred, true = logits > 0, y >= 0.5
            tp += float((pred & true).sum())
            fp += float((pred & ~true).sum())
            fn += float((~pred & true).sum())
    return {
        "bce": loss / data.targets.size,
        "precision": tp / max(tp + fp, 1.0),
        "recall": tp / max(tp + fn, 1.0),
    }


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
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = SmallCNN(trainable=True, generator=torch.Generator().manual_seed(RANDOM_CNN_SEED + seed))
    head = SegHead(net.out_channels, data.targets.shape[1])
    opt = torch.optim.Adam([*net.parameters(), *head.parameters()], lr=lr)
    frames, targets = torch.from_numpy(data.frames), torch.from_numpy(data.targets)
    history: list[dict[str, float]] = []
    for epoch in range(epochs):
        net.train()
        t0, total, seen = time.perf_counter(), 0.0, 0
        for idx in _batches(len(frames), batch, gen):
            x = frames[idx].permute(0, 3, 1, 2).float().div_(255.0)
            loss = F.binary_cross_entropy_with_logits(head(net(x)), targets[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total, seen = total + float(loss.detach()) * len(idx), seen + len(idx)
        row = {"epoch": float(epoch + 1), "train_bce": total / seen, "seconds": time.perf_counter() - t0}
        if val is not None:
            row.update({f"val_{k}": v for k, v in evaluate(net, head, val).items()})
        history.append(row)
        if on_epoch:
            on_epoch(epoch + 1, row)
    return net.freeze(), history


def save(net: SmallCNN, path: Path, meta: dict) -> Path:
    """The backbone's weights as safetensors (keys as `SmallCNN.state_dict()`), its provenance as metadata."""
    from safetensors.torch import save

    blob = save(
        {k: v.contiguous() for k, v in net.state_dict().items()},
        metadata={"transfer": json.dumps(meta, sort_keys=True)},
    )
    return atomic_write_bytes(Path(path), blob)


def _merge(parts: list[FrameSet]) -> FrameSet:
    return FrameSet(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("frames", "targets", "goals")))


def collect_sharded(
    collect_fn: Callable[..., T],
    merge: Callable[[list[T]], T],
    domain: str,
    split: str,
    frames: int,
    resolution: int,
    seed: int,
    workers: int,
) -> T:
    """`collect_fn(domain, split, n, resolution, seed)` split over `workers` processes (seeds seed*1000 + w,
    so each draws its own houses and poses), the parts joined by `merge`; seg_cnn's and sem_cnn's frames alike."""
    if workers <= 1:
        return collect_fn(domain, split, frames, resolution, seed * 1000)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    shares = [frames // workers + (w < frames % workers) for w in range(workers)]
    # spawn, not fork: the parent may already hold a renderer and torch's thread pool.
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        parts = [
            ex.submit(collect_fn, domain, split, n, resolution, seed * 1000 + w)
            for w, n in enumerate(shares)
            if n
        ]
        return merge([p.result() for p in parts])


def collect_parallel(
    domain: str, split: str, frames: int, resolution: int, seed: int, workers: int
) -> FrameSet:
    """`collect` split over `workers` processes."""
    return collect_sharded(collect, _merge, domain, split, frames, resolution, seed, workers)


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
    data = collect_parallel(domain, "train", frames, resolution, seed, workers)
    val = collect_parallel(domain, "val", val_frames, resolution, seed + 1, workers) if val_frames else None
    log(f"collected {frames} train and {val_frames} val frames in {time.perf_counter() - t0:.0f} s")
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
