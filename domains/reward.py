"""The task's light facts, importable without a simulator, scipy or gymnasium: the training
reward (its one source: transfer.config's RewardConfig takes its fields and defaults from here),
the observation kinds, and which domains render semantic frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

OBSERVATIONS: tuple[str, ...] = ("rgb", "semantic")
Observation = Literal["rgb", "semantic"]
# whose simulators render semantic frames
SEMANTIC_DOMAINS: tuple[str, ...] = (
    "pybullet-houses",
    "sapien-scenes",
)

Shaping = Literal["l2_positive_only", "delta", "positive_only"]
SHAPINGS: tuple[str, ...] = ("l2_positive_only", "delta", "positive_only")


@dataclass(frozen=True)
class Reward:
    """The training reward: procthor-rl's ObjectNav reward, as its training code computes it, by default.

    `shaping` names what the per-step shaping pays:
    - "l2_positive_only" (the paper's, as procthor-rl trains): only a new closest straight-line
      distance, max(closest - d, 0), where d is the 3D distance from the camera to the centre of
      the nearest goal instance's box. procthor-rl's training sampler builds every task with
      `distance_type="l2"` (procthor_objectnav/tasks/object_nav.py, `next_task`), and its
      `shaping()` takes that branch: no gate, no clip.
    - "delta": the change in geodesic distance to the goal's reach region, both ways (its geodesic branch).
    - "positive_only": only a new closest geodesic distance (the geodesic branch with
      `positive_only_reward`, without its 0.5 m gate and its clip to the distance moved).
    `failed_stop` is added when Done does not succeed. `coverage` > 0 adds Ye et al.'s (ICCV
    2021) exploration bonus: coverage / n * coverage_decay**t on each step, where n counts the
    episode's steps so far in the agent's `coverage_cell` x `coverage_cell` m cell, this one
    included (0: none, the paper).
    """

    step_penalty: float = -0.01
    success: float = 10.0
    shaping_weight: float = 1.0
    failed_stop: float = 0.0
    shaping: Shaping = "l2_positive_only"
    coverage: float = 0.0
    coverage_cell: float = 2.5
    coverage_decay: float = 0.995

    def __post_init__(self) -> None:  # checked once here, not on every step
        if self.shaping not in SHAPINGS:
            raise ValueError(f"unknown shaping {self.shaping!r}; allowed: {', '.join(SHAPINGS)}")

    @property
    def straight_line(self) -> bool:
        """Whether the shaping measures the straight-line distance to a goal's centre (else the geodesic one)."""
        return self.shaping == "l2_positive_only"

    def shaping_term(self, last: float, closest: float, distance: float) -> float:
        """The shaping of a step that moved the shaping's distance from `last` to `distance`
        (`closest`: the least such distance of the episode before it)."""
        gain = last - distance if self.shaping == "delta" else max(closest - distance, 0.0)
        return self.shaping_weight * gain

    def coverage_cell_of(self, x: float, y: float) -> tuple[int, int]:
        return (math.floor(x / self.coverage_cell), math.floor(y / self.coverage_cell))

    def coverage_term(self, visits: int, step: int) -> float:
        """The bonus of the episode's `step`-th step (1-based), its `visits`-th in the cell it ends in."""
        return self.coverage / visits * self.coverage_decay**step if self.coverage else 0.0
