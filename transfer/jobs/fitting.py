"""The fitting both backbone jobs share: `distill` (sem_cnn) and `visual_pretraining` (seg_cnn).

Each job keeps what makes it itself: what it renders with a pose, its targets, its loss, its
scores and its provenance. This module owns what they did alike: random views of a split's
houses (rendered over processes), Adam over shuffled minibatches for some epochs, scores summed
over a held-out set in fixed batches, and the weights written as safetensors with the provenance
in their metadata. The jobs hand it closures, so the random draws happen in the order they
always did: a seed gives the same weights bit for bit as before the two shared this module.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch
from torch import nn

from domains.geometry import Pose
from domains.task import EpisodeState, ObjectNavEnv
from transfer.io import atomic_write_bytes
from transfer.learn.backbones import tensors_sha256

T = TypeVar("T")
HORIZONS = (0, 0, 0, 30, -30)  # mostly level, as agents mostly look; some up and down views

# `schedule(optimiser, total_steps)`: a job's learning-rate schedule, stepped after every update.
Schedule = Callable[[torch.optim.Optimizer, int], torch.optim.lr_scheduler.LRScheduler]


def views(env: ObjectNavEnv, frames: int, seed: int) -> Iterator[tuple[int, EpisodeState, Pose]]:
    """`frames` random free poses of `env`'s split, each (index, episode, pose at a drawn horizon).

    Each is a new start in the same house until the env's `episodes_per_house`, then a new house;
    the horizon comes from a generator of its own, so what a job renders there draws nothing.
    """
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for i in range(frames):
        env.reset()
        ep = env.episode
        yield i, ep, Pose(ep.pose.x, ep.pose.y, ep.pose.heading, int(rng.choice(HORIZONS)))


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


def collect_splits(
    collect_fn: Callable[..., T],
    merge: Callable[[list[T]], T],
    domain: str,
    frames: int,
    val_frames: int,
    resolution: int,
    seed: int,
    workers: int,
) -> tuple[T, T | None]:
    """Training-split frames to fit on (seed `seed`) and val-split ones to score on (seed + 1; none for 0)."""
    data = collect_sharded(collect_fn, merge, domain, "train", frames, resolution, seed, workers)
    val = (
        collect_sharded(collect_fn, merge, domain, "val", val_frames, resolution, seed + 1, workers)
        if val_frames
        else None
    )
    return data, val


def as_input(rgb: torch.Tensor) -> torch.Tensor:
    """(B, R, R, 3) uint8 frames -> the (B, 3, R, R) floats in [0, 1] a backbone takes."""
    return rgb.permute(0, 3, 1, 2).float().div_(255.0)


def seeded(seed: int) -> torch.Generator:
    """The batch order's generator; seeds torch's global one too, which the layers built next initialise from."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    return gen


@dataclass(frozen=True)
class FitSettings:
    """How long and how hard `fit` trains: Adam's lr, the minibatch size, and the name its loss row takes."""

    epochs: int
    lr: float
    batch: int
    loss_name: str


def fit(
    net: nn.Module,
    params: Iterable[nn.Parameter],
    n: int,
    batch_loss: Callable[[torch.Tensor], torch.Tensor],
    gen: torch.Generator,
    settings: FitSettings,
    *,
    schedule: Schedule | None = None,
    score: Callable[[], dict[str, float]] | None = None,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
) -> list[dict[str, float]]:
    """Adam on `params` over `epochs` passes of `n` samples in shuffled minibatches; the per-epoch rows.

    `batch_loss(indices)` is the job's loss on those samples (it may draw from `gen`, after the
    epoch's permutation); `net` is put in train mode each epoch, since `score` (the held-out
    scores, as `val_*`) puts it in eval mode. A row: epoch, `loss_name` (the sample-weighted
    mean loss), seconds, then the scores.
    """
    epochs, lr, batch, loss_name = settings.epochs, settings.lr, settings.batch, settings.loss_name
    opt = torch.optim.Adam(params, lr=lr)
    sched = schedule(opt, epochs * ((n + batch - 1) // batch)) if schedule else None
    history: list[dict[str, float]] = []
    for epoch in range(epochs):
        net.train()
        t0, total, seen = time.perf_counter(), 0.0, 0
        for idx in torch.randperm(n, generator=gen).split(batch):
            loss = batch_loss(idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if sched is not None:
                sched.step()
            total, seen = total + float(loss.detach()) * len(idx), seen + len(idx)
        row = {"epoch": float(epoch + 1), loss_name: total / seen, "seconds": time.perf_counter() - t0}
        if score is not None:
            row.update({f"val_{k}": v for k, v in score().items()})
        history.append(row)
        if on_epoch:
            on_epoch(epoch + 1, row)
    return history


def held_out_sums(
    net: nn.Module, n: int, batch: int, sums_of: Callable[[slice], dict[str, float]]
) -> dict[str, float]:
    """`sums_of(rows)`, a job's per-batch sums (losses times samples, confusion counts), added up over
    `n` held-out samples in order, the net in eval mode and without gradients."""
    net.eval()
    totals: dict[str, float] = {}
    with torch.no_grad():
        for i in range(0, n, batch):
            for k, v in sums_of(slice(i, i + batch)).items():
                totals[k] = totals.get(k, 0.0) + v
    return totals


def confusion(pred: torch.Tensor, true: torch.Tensor) -> dict[str, float]:
    """True positives, false positives and false negatives of two boolean tensors."""
    return {
        "tp": float((pred & true).sum()),
        "fp": float((pred & ~true).sum()),
        "fn": float((~pred & true).sum()),
    }


def precision_recall(counts: dict[str, float]) -> tuple[float, float]:
    """Precision and recall from `confusion`'s counts summed; 0 where nothing was predicted or present."""
    tp, fp, fn = counts["tp"], counts["fp"], counts["fn"]
    return tp / max(tp + fp, 1.0), tp / max(tp + fn, 1.0)


def epoch_logger(epochs: int, log: Callable[[str], None]) -> Callable[[int, dict[str, float]], None]:
    """`fit`'s on_epoch that logs a row as one line: `epoch e/E: name value, ...`."""
    return lambda e, r: log(
        f"epoch {e}/{epochs}: " + ", ".join(f"{k} {v:.4f}" for k, v in r.items() if k != "epoch")
    )


def save_weights(net: nn.Module, path: Path, meta: dict, *, hashed: bool = False) -> Path:
    """The net's state dict as safetensors, `meta` (the provenance) as JSON in its metadata; `hashed`
    adds the tensors' sha256, which loading a shipped sem_cnn checks (`backbones.check_provenance`)."""
    from safetensors.torch import save as to_bytes

    tensors = {k: v.contiguous() for k, v in net.state_dict().items()}
    if hashed:
        meta = {**meta, "tensors_sha256": tensors_sha256(tensors)}
    return atomic_write_bytes(
        Path(path), to_bytes(tensors, metadata={"transfer": json.dumps(meta, sort_keys=True)})
    )
