"""Reference agents: the privileged expert (upper bound, SEL's w_i) and uniform random (floor)."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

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


class PolicyAgent:
    """A trained policy acting from pixels: samples its actions, keeps its GRU state per episode.

    The env's goal index is mapped to the policy's goal row by name, so an agent trained on the
    16 categories can act in a domain that asks for a subset.
    """

    name = "policy"

    def __init__(self, policy, seed: int = 0) -> None:  # noqa: ANN001 - an EmbCLIPPolicy
        self.policy = policy.eval()
        self._gen = torch.Generator().manual_seed(seed)
        self._rows: list[int] = []
        self._usage_sum: torch.Tensor | None = None  # summed code probabilities over every step
        self._usage_steps = 0

    def reset(self, env: ObjectNavEnv) -> None:
        names = self.policy.goal_names
        self._rows = [names.index(g) for g in env.domain.goal_categories]
        self._hidden = self.policy.initial_hidden(1)
        self._prev = torch.tensor([self.policy.n_actions])
        self._mask = torch.zeros(1)

    @torch.no_grad()
    def act(self, obs: dict, env: ObjectNavEnv) -> int:
        feats = self.policy.encode(torch.from_numpy(obs["rgb"])[None])
        goal = torch.tensor([self._rows[int(obs["goal"])]])
        out = self.policy.act(feats, goal, self._prev, self._hidden, self._mask)
        action = torch.multinomial(torch.softmax(out.logits.reshape(1, -1), -1), 1, generator=self._gen).reshape(1)
        self._hidden, self._prev, self._mask = out.hidden, action, torch.ones(1)
        if out.probs is not None:
            p = out.probs.reshape(-1).double()
            self._usage_sum = p if self._usage_sum is None else self._usage_sum + p
            self._usage_steps += 1
        return int(action)

    def usage(self):  # noqa: ANN201 - numpy (K,) or None
        """Mean code probabilities over every step acted so far (None without a codebook)."""
        return None if self._usage_sum is None else (self._usage_sum / self._usage_steps).numpy()


AGENTS = {"expert": ExpertAgent, "random": RandomAgent}
