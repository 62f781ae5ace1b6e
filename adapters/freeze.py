"""Freeze plans: which named parameter groups stay fixed while the rest are finetuned.

A plan names groups, never parameters, so `--freeze policy,codebook` means the same thing for
every bottleneck. Freezing is `requires_grad = False` (the optimiser is built from trainable
parameters only) plus a snapshot, so the claim "frozen" is checked bit for bit afterwards.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from adapters.errors import AdaptError


@dataclass(frozen=True)
class FreezePlan:
    frozen: tuple[str, ...]
    trainable: tuple[str, ...]


def parse_freeze(
    text: str,
    groups: Sequence[str],
    unfreeze: Iterable[str] = (),
    always_frozen: Iterable[str] = ("backbone",),
) -> FreezePlan:
    """`"policy,codebook"` or `"none"` -> a plan over `groups`. Groups in `always_frozen` are
    frozen unless named in `unfreeze` (the paper never finetunes its CLIP backbone)."""
    names = [] if text.strip() == "none" else [g.strip() for g in text.split(",") if g.strip()]
    unfreeze = list(unfreeze)
    for given, what in ((names, "--freeze"), (unfreeze, "--unfreeze")):
        unknown = [g for g in given if g not in groups]
        if unknown:
            raise AdaptError(
                f"{what}: unknown group {', '.join(map(repr, unknown))}; allowed: {', '.join(groups)}"
                + (" or none" if what == "--freeze" else "")
            )
    if not names and text.strip() != "none":
        raise AdaptError(f"--freeze is empty; allowed: none or a comma list of {', '.join(groups)}")
    clash = set(names) & set(unfreeze)
    if clash:
        raise AdaptError(f"group {', '.join(sorted(clash))} is both frozen and unfrozen")
    frozen = {*names, *(g for g in always_frozen if g not in unfreeze)}
    return FreezePlan(tuple(g for g in groups if g in frozen), tuple(g for g in groups if g not in frozen))


def apply_freeze(
    module: nn.Module, groups: Mapping[str, Sequence[str]], plan: FreezePlan
) -> dict[str, dict[str, int]]:
    """Set requires_grad by plan; returns {group: {"trainable": n, "frozen": n}} parameter counts."""
    params = dict(module.named_parameters())
    counts: dict[str, dict[str, int]] = {}
    for group, names in groups.items():
        frozen = group in plan.frozen
        for name in names:
            params[name].requires_grad_(not frozen)
        n = sum(params[name].numel() for name in names)
        counts[group] = {"trainable": 0 if frozen else n, "frozen": n if frozen else 0}
    return counts


def snapshot(module: nn.Module, names: Iterable[str]) -> dict[str, torch.Tensor]:
    """Copies of the named parameters, to compare with after training."""
    params = dict(module.named_parameters())
    return {name: params[name].detach().clone() for name in names}


def changed(module: nn.Module, before: Mapping[str, torch.Tensor]) -> list[str]:
    """Names whose tensors are not bit-identical to the snapshot (bytes compared, so -0.0 != 0.0 and NaN == NaN)."""
    params = dict(module.named_parameters())
    out = []
    for name, old in before.items():
        new = params[name].detach()
        same = (
            new.shape == old.shape
            and new.dtype == old.dtype
            and torch.equal(new.contiguous().view(torch.uint8), old.contiguous().view(torch.uint8))
        )
        if not same:
            out.append(name)
    return out


class FrozenMoved(RuntimeError):
    """A tensor of a frozen group changed during training: the run is failed, never labelled."""


def freeze_guard(
    module: nn.Module, groups: Mapping[str, Sequence[str]], plan: FreezePlan
) -> Callable[[], dict]:
    """Apply `plan` to `module` (which holds the weights training starts from) and return the check to run
    after training: it raises FrozenMoved if a frozen tensor changed, else returns the summary's
    `adapt/*` and `params/GROUP/*` entries. Adapting and resuming an adaptation both use it."""
    counts = apply_freeze(module, groups, plan)
    before = snapshot(module, [n for g in plan.frozen for n in groups[g]])

    def check() -> dict:
        moved = changed(module, before)
        if moved:
            raise FrozenMoved(f"frozen parameters changed during adaptation: {', '.join(moved[:5])}")
        return {
            "adapt/frozen_identical": True,
            "adapt/frozen_tensors": len(before),
            **{f"params/{g}/{k}": v for g, c in counts.items() for k, v in c.items()},
        }

    return check
