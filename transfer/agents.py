"""Reference agents: the privileged expert (upper bound, SEL's w_i) and uniform random (floor)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from domains.geometry import Pose, apply_action
from domains.task import ObjectNavEnv


class Agent(Protocol):
    name: str

    def reset(self, env: ObjectNavEnv) -> None: ...

    def act(self, obs: dict, env: ObjectNavEnv) -> int: ...


class RandomAgent:
    """Uniform over all actions, Done included, seeded for repeatable evaluations."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)

    def reset(self, env: ObjectNavEnv) -> None:
        pass

    def act(self, obs: dict, env: ObjectNavEnv) -> int:
        return int(self._rng.integers(env.action_space.n))


class ExpertAgent:
    """Follows the shortest plan from privileged state; replans if the world disagrees."""

    name = "expert"

    def __init__(self) -> None:
        self._queue: list[str] = []
        self._expected: Pose | None = None

    def reset(self, env: ObjectNavEnv) -> None:
        self._queue = list(env.expert_plan().actions)
        self._expected = None

    def act(self, obs: dict, env: ObjectNavEnv) -> int:
        if not self._queue or (self._expected is not None and env.episode.pose != self._expected):
            self._queue = list(env.expert_plan().actions)
        action = self._queue.pop(0)
        # Remember where the plan expects to be, so a blocked step triggers a replan.
        self._expected, _ = apply_action(env.episode.pose, action, env.domain.motion, env.scene.obstacles)
        return env.actions.index(action)


AGENTS = {"expert": ExpertAgent, "random": RandomAgent}
