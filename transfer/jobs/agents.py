"""Reference agents: the privileged expert (upper bound, SEL's w_i) and uniform random (floor).

Torch-free; the trained policy's agent is transfer.jobs.evaluation.PolicyAgent.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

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
    """Follows the shortest plan from privileged state; replans if a step fails or the plan runs out.

    The plan is made with the env's own `apply_action`, so a replan means the world changed
    under it (a different simulator's env, say): cheap insurance, not the normal path.
    """

    name = "expert"

    def __init__(self) -> None:
        self._queue: list[str] = []
        self._invalid = 0

    def reset(self, env: ObjectNavEnv) -> None:
        self._queue = list(env.expert_plan().actions)
        self._invalid = 0

    def act(self, obs: dict, env: ObjectNavEnv) -> int:
        if not self._queue or env.episode.invalid > self._invalid:
            self._queue = list(env.expert_plan().actions)
            self._invalid = env.episode.invalid
        return env.actions.index(self._queue.pop(0))


AGENTS = {"expert": ExpertAgent, "random": RandomAgent}
