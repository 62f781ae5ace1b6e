"""The fitting loop sem_cnn and seg_cnn share (transfer.jobs.fitting): the same random draws in the
same order as the loop it replaced, seeded fits that repeat bit for bit, held-out sums and the
provenance written with the weights. Synthetic frames, no renderer: seconds in all."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from domains.semantic import N_CLASSES, SEMANTIC_MARK
from transfer.jobs import distill, fitting
from transfer.jobs import visual_pretraining as vp
from transfer.learn.backbones import provenance, tensors_sha256


def _reference_fit(seed: int, x: torch.Tensor, y: torch.Tensor) -> tuple[nn.Module, list[float]]:
    """The loop distill.train ran before fitting.fit existed, written out on a linear model."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = nn.Linear(4, 2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    steps = 3 * ((len(x) + 8 - 1) // 8)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-2, total_steps=steps, pct_start=0.1)
    losses = []
    for _ in range(3):
        net.train()
        total, seen = 0.0, 0
        for idx in torch.randperm(len(x), generator=gen).split(8):
            noisy = x[idx] + 0.1 * torch.randn(x[idx].shape, generator=gen)
            loss = nn.functional.mse_loss(net(noisy), y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total, seen = total + float(loss.detach()) * len(idx), seen + len(idx)
        losses.append(total / seen)
    return net, losses


def test_fit_draws_and_steps_as_the_loop_it_replaced(one_thread: None) -> None:
    x, y = torch.rand(21, 4), torch.rand(21, 2)  # 21: the last minibatch is short
    want, want_losses = _reference_fit(5, x, y)
    gen = fitting.seeded(5)
    net = nn.Linear(4, 2)
    batches: list[torch.Tensor] = []

    def loss(idx: torch.Tensor) -> torch.Tensor:
        batches.append(idx)
        # draws from the batch order's generator, as distill's augmentation does
        noisy = x[idx] + 0.1 * torch.randn(x[idx].shape, generator=gen)
        return nn.functional.mse_loss(net(noisy), y[idx])

    rows: list[int] = []
    history = fitting.fit(
        net,
        net.parameters(),
        len(x),
        loss,
        gen,
        fitting.FitSettings(3, 1e-2, 8, "train_loss"),
        schedule=lambda opt, steps: torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=1e-2, total_steps=steps, pct_start=0.1
        ),
        score=lambda: {"score": 1.0},
        on_epoch=lambda e, r: rows.append(e),
    )
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), want.state_dict().values()))
    assert [r["train_loss"] for r in history] == want_losses
    assert [len(b) for b in batches] == [8, 8, 5] * 3 and rows == [1, 2, 3]
    assert list(history[0]) == ["epoch", "train_loss", "seconds", "val_score"]


def _pairs(n: int, px: int, seed: int) -> distill.PairSet:
    rng = np.random.default_rng(seed)
    sem = np.stack(
        [
            rng.integers(0, N_CLASSES, (n, px, px)),
            rng.integers(0, 256, (n, px, px)),
            np.full((n, px, px), SEMANTIC_MARK),
        ],
        axis=-1,
    ).astype(np.uint8)
    return distill.PairSet(rng.integers(0, 256, (n, px, px, 3), dtype=np.uint8), sem)


def _frames(n: int, px: int, seed: int) -> vp.FrameSet:
    rng = np.random.default_rng(seed)
    return vp.FrameSet(
        rng.integers(0, 256, (n, px, px, 3), dtype=np.uint8),
        rng.random((n, 16, 7, 7), dtype=np.float32),
        np.zeros(n, np.int64),
    )


def _same(a: nn.Module, b: nn.Module) -> bool:
    return all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))


def test_a_seed_fits_each_backbone_to_the_same_weights_again(one_thread: None) -> None:
    pairs, frames = _pairs(8, 32, 0), _frames(8, 32, 0)
    sem = [distill.train(pairs, epochs=1, batch=4, seed=s)[0] for s in (3, 3, 4)]
    seg = [vp.train(frames, epochs=1, batch=4, seed=s)[0] for s in (3, 3, 4)]
    for a, b, other in (sem, seg):
        assert _same(a, b) and not _same(a, other)


def test_held_out_sums_add_batches_in_order_and_score_precision_recall() -> None:
    seen: list[slice] = []

    def sums(rows: slice) -> dict[str, float]:
        seen.append(rows)
        return {"n": float(len(range(10)[rows]))}

    assert fitting.held_out_sums(nn.Linear(1, 1), 10, 4, sums) == {"n": 10.0}
    assert [(s.start, s.stop) for s in seen] == [(0, 4), (4, 8), (8, 12)]
    pred, true = torch.tensor([1, 1, 0, 0], dtype=torch.bool), torch.tensor([1, 0, 1, 1], dtype=torch.bool)
    counts = fitting.confusion(pred, true)
    assert counts == {"tp": 1.0, "fp": 1.0, "fn": 2.0}
    assert fitting.precision_recall(counts) == (0.5, 1 / 3)
    assert fitting.precision_recall({"tp": 0.0, "fp": 0.0, "fn": 0.0}) == (0.0, 0.0)  # nothing: 0, not a /0


def test_the_weights_carry_their_provenance_and_a_hash_only_when_asked(tmp_path: Path) -> None:
    from safetensors.torch import load_file

    net = nn.Linear(3, 2)
    plain = fitting.save_weights(net, tmp_path / "plain.safetensors", {"frames": 1})
    hashed = fitting.save_weights(net, tmp_path / "hashed.safetensors", {"frames": 1}, hashed=True)
    assert provenance(plain) == {"frames": 1}
    assert provenance(hashed) == {"frames": 1, "tensors_sha256": tensors_sha256(load_file(str(hashed)))}
    assert set(load_file(str(plain))) == set(net.state_dict())


def test_an_epoch_logs_one_line_without_its_number_twice() -> None:
    lines: list[str] = []
    fitting.epoch_logger(4, lines.append)(2, {"epoch": 2.0, "train_loss": 0.5, "seconds": 1.25})
    assert lines == ["epoch 2/4: train_loss 0.5000, seconds 1.2500"]


def test_one_worker_collects_with_the_seed_times_1000_and_val_with_the_next() -> None:
    def collect(domain: str, split: str, n: int, resolution: int, seed: int) -> list[tuple[str, int, int]]:
        return [(split, n, seed)]

    one = fitting.collect_sharded(collect, lambda parts: sum(parts, []), "d", "train", 5, 16, 2, 1)
    assert one == [("train", 5, 2000)]
    data, val = fitting.collect_splits(collect, lambda parts: sum(parts, []), "d", 5, 0, 16, 2, 1)
    assert data == one and val is None
    _, val = fitting.collect_splits(collect, lambda parts: sum(parts, []), "d", 5, 3, 16, 2, 1)
    assert val == [("val", 3, 3000)]  # val frames draw with seed + 1
