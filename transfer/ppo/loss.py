"""The clipped PPO objective (Schulman et al. 2017), as a pure function of tensors."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class LossTerms:
    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor


def ppo_loss(new_logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, values: torch.Tensor, returns: torch.Tensor,
             entropy: torch.Tensor, clip: float, value_coef: float, entropy_coef: float, normalize: bool = True) -> LossTerms:
    """Clipped surrogate + value error + entropy bonus, all means over the batch's elements."""
    if normalize and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    ratio = torch.exp(new_logp - old_logp)
    surrogate = torch.min(ratio * advantages, torch.clamp(ratio, 1 - clip, 1 + clip) * advantages)
    policy = -surrogate.mean()
    value = 0.5 * (returns - values).pow(2).mean()
    ent = entropy.mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - (new_logp - old_logp)).mean()
        clip_fraction = ((ratio - 1).abs() > clip).float().mean()
    return LossTerms(policy + value_coef * value - entropy_coef * ent, policy, value, ent, approx_kl, clip_fraction)
