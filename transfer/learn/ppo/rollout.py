"""The rollout buffer: preallocated (T, N, ...) tensors, so every shape is visible here.

With a frozen backbone the buffer keeps its features (computed once, while acting), so the
update never runs the backbone; with a trainable one it keeps the frames instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Rollout:
    obs: torch.Tensor  # (T, N, C, 7, 7) float features, or (T, N, H, W, 3) uint8 frames
    goal: torch.Tensor  # (T, N) long
    prev_action: torch.Tensor  # (T, N) long; n_actions = none (first step of an episode)
    masks: torch.Tensor  # (T, N) float; 0 where step t starts a new episode
    actions: torch.Tensor  # (T, N) long
    logp: torch.Tensor  # (T, N)
    values: torch.Tensor  # (T + 1, N); the last row bootstraps
    rewards: torch.Tensor  # (T, N)
    dones: torch.Tensor  # (T, N) float; the episode ended at step t
    hidden0: torch.Tensor  # (N, H) GRU state before step 0
    # (T, N) long: the expert's action at each visited state (imitation rollouts; else zeros)
    expert: torch.Tensor
    # (T, N) float: 1 where Done would succeed at step t's observation (ppo.stop_aux_coef > 0; else zeros)
    labels: torch.Tensor
    views: torch.Tensor  # (T, N) float: 1 where an instance of the goal shows in step t's observation (ppo.goal_aux_coef > 0; else zeros)
    collected: int = -1  # steps actually collected (< T when the straggler rule cut it short); -1: all T
    imitation: bool = False  # an imitation rollout: the loss is behaviour cloning on `expert`

    @classmethod
    def empty(
        cls,
        steps: int,
        envs: int,
        obs_shape: tuple[int, ...],
        obs_dtype: torch.dtype,
        hidden: int,
        device: torch.device | str = "cpu",
    ) -> Rollout:
        z = lambda *s, dtype=torch.float32: torch.zeros(*s, dtype=dtype, device=device)
        return cls(
            obs=z(steps, envs, *obs_shape, dtype=obs_dtype),
            goal=z(steps, envs, dtype=torch.long),
            prev_action=z(steps, envs, dtype=torch.long),
            masks=z(steps, envs),
            actions=z(steps, envs, dtype=torch.long),
            logp=z(steps, envs),
            values=z(steps + 1, envs),
            rewards=z(steps, envs),
            dones=z(steps, envs),
            hidden0=z(envs, hidden),
            expert=z(steps, envs, dtype=torch.long),
            labels=z(steps, envs),
            views=z(steps, envs),
            collected=steps,
        )

    @property
    def steps(self) -> int:
        """Valid time steps: rows past them are padding (zeros) that the loss weighs 0."""
        return self.goal.shape[0] if self.collected < 0 else self.collected

    def envs_slice(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """Whole sequences of a subset of envs: recurrent minibatches keep time order."""
        return {
            "obs": self.obs[:, idx],
            "goal": self.goal[:, idx],
            "prev_action": self.prev_action[:, idx],
            "masks": self.masks[:, idx],
            "actions": self.actions[:, idx],
            "logp": self.logp[:, idx],
            # what the critic said while acting: the clipped value loss's anchor
            "values": self.values[:-1, idx],
            "hidden0": self.hidden0[idx],
            "expert": self.expert[:, idx],
            "labels": self.labels[:, idx],
            "views": self.views[:, idx],
        }
