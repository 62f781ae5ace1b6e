"""The models, their one source: CLI name -> (bottleneck, the paper's name). "none" is EmbCLIP."""

from __future__ import annotations

from typing import Literal

from transfer.errors import UserError

MODELS: dict[str, tuple[str, str]] = {
    "baseline": ("none", "EmbCLIP"),
    "codebook": ("codebook", "EmbCLIP-Codebook"),
    "codebook-topk": ("codebook_topk", "EmbCLIP-Codebook (top-k)"),
    "codebook-nodropout": ("codebook_nodropout", "EmbCLIP-Codebook (no dropout)"),
    "codebook-visual": ("codebook_visual", "EmbCLIP-Codebook (visual)"),
    "ae": ("ae", "EmbCLIP-AE"),
}
BOTTLENECKS: tuple[str, ...] = tuple(b for b, _ in MODELS.values())
# = BOTTLENECKS (a test checks): a Literal for the type checker
Bottleneck = Literal["none", "codebook", "codebook_topk", "codebook_nodropout", "codebook_visual", "ae"]


def paper_name(bottleneck: str) -> str:
    """The paper's name of a model by its bottleneck ("none" -> "EmbCLIP")."""
    return next(name for b, name in MODELS.values() if b == bottleneck)


def bottleneck_of(model: str) -> str:
    """A CLI model name's bottleneck; UserError naming the allowed names."""
    if model not in MODELS:
        raise UserError(f"unknown model {model!r}; allowed: {', '.join(MODELS)}")
    return MODELS[model][0]
