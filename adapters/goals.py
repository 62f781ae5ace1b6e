"""Goal remapping by name: the pretrained agent's embedding rows, in the target's order.

Actions are matched by name in adapters.diff (unmatched names are an error there)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from adapters.errors import AdaptError


@dataclass(frozen=True)
class GoalPruning:
    rows: tuple[int, ...]  # source row of each target goal, in the target's order
    kept: tuple[str, ...]
    dropped: tuple[str, ...]  # source categories the target lacks: their rows are removed


def goal_pruning(source: Sequence[str], target: Sequence[str]) -> GoalPruning:
    """Keep the rows of the target's categories (by name), drop the rest; a target category the
    agent never learned has no row to start from, which is an error, not a random row."""
    unknown = [g for g in target if g not in source]
    if unknown:
        raise AdaptError(
            f"target goal {', '.join(map(repr, unknown))} unknown to the pretrained agent; it knows: {', '.join(source)}"
        )
    return GoalPruning(
        tuple(source.index(g) for g in target), tuple(target), tuple(g for g in source if g not in target)
    )


def prune_rows(weight: torch.Tensor, pruning: GoalPruning) -> torch.Tensor:
    """(n_source, d) embedding weight -> (n_target, d), row i = the source row of target goal i."""
    return weight[list(pruning.rows)].clone()
