"""The clipped PPO objective (Schulman et al. 2017), as a pure function of tensors."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.nn import functional as F


@dataclass(frozen=True)
class LossTerms:
    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor
    clip_fraction: torch.Tensor


@dataclass(frozen=True)
class LossCoefs:
    """The clipped objective's settings (a run's ppo.clip, value_coef, entropy_coef, value_clip)."""

    clip: float
    value_coef: float
    entropy_coef: float
    # Clip the value prediction's move to +-clip around the value the rollout recorded, and take the
    # larger of the clipped and unclipped errors: the paper's PPO (procthor-rl trains with allenact's
    # PPO loss, allenact/algorithms/onpolicy_sync/losses/ppo.py: use_clipped_value_loss=True).
    value_clip: bool = False


Reduce = Callable[[torch.Tensor], torch.Tensor]  # a sum over every rank's batch (identity in one process)


def normalize_advantages(
    advantages: torch.Tensor, weights: torch.Tensor | None = None, reduce: Reduce | None = None
) -> torch.Tensor:
    """(A - mean) / (std + 1e-8) over the batch's elements (unbiased std, as torch.std).

    weights (0/1, A's shape) leave padding out; `reduce` sums the statistics over every rank's
    share, so a batch split across ranks is normalised as the whole batch would be.
    """
    if weights is None and reduce is None:  # one process: exactly torch's mean and std
        return (
            (advantages - advantages.mean()) / (advantages.std() + 1e-8)
            if advantages.numel() > 1
            else advantages
        )
    w = torch.ones_like(advantages) if weights is None else weights
    reduce = reduce or (lambda x: x)
    count_sum = reduce(torch.stack([w.sum(), (advantages * w).sum()]))
    count, mean = count_sum[0], count_sum[1] / count_sum[0]
    if count <= 1:
        return advantages - mean
    var = reduce(((advantages - mean).pow(2) * w).sum()) / (count - 1)
    return (advantages - mean) / (var.sqrt() + 1e-8)


def ppo_loss(
    new_logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    values: torch.Tensor,
    returns: torch.Tensor,
    entropy: torch.Tensor,
    coefs: LossCoefs,
    weights: torch.Tensor | None = None,
    old_values: torch.Tensor | None = None,
) -> LossTerms:
    """Clipped surrogate + value error + entropy bonus, all means over the batch's elements.

    `advantages` come normalised (`normalize_advantages`): under DD-PPO over the whole job's
    batch, which this function cannot see. weights (0/1) make every mean a weighted one: rows a
    cut-short rollout did not collect count 0. `old_values`, the values the rollout recorded, are
    read only with `coefs.value_clip`.
    """
    clip = coefs.clip
    mean = torch.mean if weights is None else (lambda x: (x * weights).sum() / weights.sum())
    ratio = torch.exp(new_logp - old_logp)
    surrogate = torch.min(ratio * advantages, torch.clamp(ratio, 1 - clip, 1 + clip) * advantages)
    policy = -mean(surrogate)
    error = (returns - values).pow(2)
    if coefs.value_clip:
        if old_values is None:
            raise ValueError("value_clip needs the rollout's old_values")
        moved = old_values + (values - old_values).clamp(-clip, clip)
        error = torch.max(error, (returns - moved).pow(2))
    value = 0.5 * mean(error)
    ent = mean(entropy)
    with torch.no_grad():
        approx_kl = mean((ratio - 1) - (new_logp - old_logp))
        clip_fraction = mean(((ratio - 1).abs() > clip).float())
    return LossTerms(
        policy + coefs.value_coef * value - coefs.entropy_coef * ent,
        policy,
        value,
        ent,
        approx_kl,
        clip_fraction,
    )


DONE = 3  # the Done action's index (domains.task.ACTIONS, ProcTHOR's order)


def clone_loss(
    logp_all: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, float]:
    """Behaviour cloning: the mean negative log-probability of the teacher's actions `labels`, and
    the share of states whose most likely action is the teacher's (0/1 `weights` leave padding out)."""
    nll = -logp_all.gather(-1, labels[..., None]).squeeze(-1)
    agree = (logp_all.argmax(-1) == labels).float()
    if weights is None:
        return nll.mean(), float(agree.mean())
    n = weights.sum().clamp(min=1.0)
    return (nll * weights).sum() / n, float((agree * weights).sum() / n)


def balanced_bce(
    log_pos: torch.Tensor, log_neg: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Class-balanced binary cross-entropy: log_pos and log_neg (...) are the log-probabilities of
    label 1 and 0, labels and weights (...). The mean over positives and the mean over negatives
    weigh half each, so a rare class counts as much as a common one; a class absent from the batch
    contributes nothing."""
    w = torch.ones_like(labels) if weights is None else weights
    pos, neg = labels * w, (1 - labels) * w
    terms = []
    for mask, logp in ((pos, log_pos), (neg, log_neg)):
        if float(mask.sum()) > 0:
            terms.append(-(logp * mask).sum() / mask.sum())
    return torch.stack(terms).mean() if terms else log_pos.sum() * 0.0


def stop_loss(
    logp_all: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None, done: int = DONE
) -> torch.Tensor:
    """Class-balanced BCE of the policy's Done probability against 0/1 labels (1: Done would succeed
    there): the rare states where Done pays count as much as the many where it does not.
    logp_all (..., A) log-probabilities; labels and weights (...)."""
    log_done = logp_all[..., done]
    log_not = torch.logsumexp(torch.cat([logp_all[..., :done], logp_all[..., done + 1 :]], dim=-1), dim=-1)
    return balanced_bce(log_done, log_not, labels, weights)


def view_loss(
    logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Class-balanced BCE of a goal-in-view head's logits (...) against 0/1 labels (1: an instance of the goal shows)."""
    return balanced_bce(F.logsigmoid(logits), F.logsigmoid(-logits), labels, weights)


def balanced_accuracy(
    logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None
) -> float:
    """The mean of the true-positive and true-negative rates of `logits > 0` (0.5 is chance; a class absent counts as 1)."""
    w = torch.ones_like(labels) if weights is None else weights
    hit = ((logits > 0).float() == labels).float() * w
    rates = [
        float((hit * m).sum() / m.sum()) if float(m.sum()) > 0 else 1.0
        for m in (labels * w, (1 - labels) * w)
    ]
    return sum(rates) / 2
