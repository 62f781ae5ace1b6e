"""Generalised advantage estimation (Schulman et al. 2016), as a pure function of tensors."""

from __future__ import annotations

import torch


def compute_gae(
    rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns for a (T, N) rollout.

    rewards, dones: (T, N); dones[t] = 1 when the episode ended at step t (no bootstrap past it;
    a time-limit truncation is treated as an end too). values: (T + 1, N), the last row the value
    of the observation after the rollout. Returns (advantages (T, N), returns (T, N)).
    """
    steps = rewards.shape[0]
    if values.shape[0] != steps + 1 or dones.shape != rewards.shape:
        raise ValueError(
            f"shapes: rewards {tuple(rewards.shape)}, dones {tuple(dones.shape)}, values {tuple(values.shape)} (needs T + 1 rows)"
        )
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(steps)):
        live = 1.0 - dones[t]
        delta = rewards[t] + gamma * values[t + 1] * live - values[t]
        last = delta + gamma * lam * live * last
        adv[t] = last
    return adv, adv + values[:-1]
