"""Typed requests: what a command asks for, built once by the CLI and passed whole through
`transfer.api` and `transfer.launch` to the job that runs it. Torch-free, so the CLI builds them
without importing a learner."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AdaptRequest:
    """`transfer adapt`: a pretrained agent carried into `domain`, finetuning what `freeze` leaves trainable."""

    source: str  # a finished pretrain run: RUN, RUN:STEP or pretrained:NAME
    domain: str = "sapien-scenes"
    freeze: str = "policy,codebook"  # "none" or a comma list of parameter groups
    unfreeze: tuple[str, ...] = ()  # groups frozen by default that train anyway (backbone)
    lr: float | None = None  # Adam's lr; None: the source run's ppo.lr
    preset: str | None = None  # the scale (ppo and run keys) of a preset
    overrides: tuple[str, ...] = ()  # `key=value` config overrides, applied last
    seed: int | None = None  # None: the source run's seed
    allow_oracle: bool = False  # accept a source pretrained on privileged perception
