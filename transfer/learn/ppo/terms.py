"""The update's loss as a sum of named terms, each a function of one minibatch's forward pass.

A rollout's phase is chosen once (`phase_of`): behaviour cloning in the imitation warm-up, the
critic alone in a critic warm-up, PPO after them. `phase_terms` lists what that phase sums:

    imitation      clone (the teacher's labels) + value            [+ goal-in-view]
    critic warm-up value
    rl             PPO's objective [+ stop] [+ kickstart] [+ goal-in-view]

Each term returns its weighted loss and its metrics; `compose` adds the losses in the listed
order (the order fixes the float sum's bits, which tests/test_update_terms.py holds) and merges
the metrics. The clipped objective's statistics (policy, value, entropy, KL, clip fraction) are
computed once per minibatch, whatever the phase, and reported by the one term that reads them.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from transfer.config import PPOConfig
from transfer.learn.ppo.loss import LossTerms, balanced_accuracy, clone_loss, stop_loss, view_loss


class Phase(enum.Enum):
    IMITATION = "imitation"
    CRITIC_WARMUP = "critic_warmup"
    RL = "rl"


def phase_of(imitation: bool, critic_only: bool) -> Phase:
    """An imitation rollout clones; one in the critic warm-up trains the critic alone; any other is PPO's."""
    return Phase.IMITATION if imitation else Phase.CRITIC_WARMUP if critic_only else Phase.RL


@dataclass(frozen=True)
class Minibatch:
    """What the terms read from one minibatch: the forward pass's outputs and the rollout's labels, all (T, B)."""

    logp_all: torch.Tensor  # (T, B, A) log-probabilities of every action
    ppo: LossTerms  # the clipped objective's statistics of this forward pass
    expert: torch.Tensor  # the teacher's action at each state
    labels: torch.Tensor  # 1 where Done would succeed
    views: torch.Tensor  # 1 where an instance of the goal shows
    # (T, B, D) the goal-conditioned embedding, the goal-in-view head's input
    conditioned: torch.Tensor | None
    weights: torch.Tensor | None  # 0/1, padding rows 0; None: every row counts


Term = Callable[[Minibatch], tuple[torch.Tensor, dict[str, float]]]


def _ppo_metrics(t: LossTerms) -> dict[str, float]:
    return {
        f"losses/{k}": float(getattr(t, k).detach())
        for k in ("policy", "value", "entropy", "approx_kl", "clip_fraction")
    }


def ppo_objective(b: Minibatch) -> tuple[torch.Tensor, dict[str, float]]:
    """Clipped surrogate + value_coef * value error - entropy_coef * entropy (`ppo_loss`'s total)."""
    return b.ppo.total, _ppo_metrics(b.ppo)


def value_objective(value_coef: float) -> Term:
    """The value error alone: the critic learns the returns while the actor is left as it is."""

    def term(b: Minibatch) -> tuple[torch.Tensor, dict[str, float]]:
        return value_coef * b.ppo.value, _ppo_metrics(b.ppo)

    return term


def clone(name: str, coef: float) -> Term:
    """Behaviour cloning on the teacher's labels: `losses/imitation` in the warm-up, `losses/kickstart` after it."""

    def term(b: Minibatch) -> tuple[torch.Tensor, dict[str, float]]:
        bc, agree = clone_loss(b.logp_all, b.expert, b.weights)
        return coef * bc, {f"losses/{name}": float(bc.detach()), "losses/expert_agreement": agree}

    return term


def stop(coef: float) -> Term:
    """The Done probability held to the label "Done would succeed here" (class-balanced)."""

    def term(b: Minibatch) -> tuple[torch.Tensor, dict[str, float]]:
        loss = stop_loss(b.logp_all, b.labels, b.weights)
        return coef * loss, {
            "losses/stop_aux": float(loss.detach()),
            "train/stop_label_rate": float(b.labels.mean()),
        }

    return term


def goal_in_view(head: nn.Module, coef: float) -> Term:
    """A linear head on the goal-conditioned embedding predicts whether the goal shows (class-balanced)."""

    def term(b: Minibatch) -> tuple[torch.Tensor, dict[str, float]]:
        assert b.conditioned is not None  # the policy's forward always returns it
        # the forward pass's own embedding: no second encoder pass
        z = head(b.conditioned.float()).squeeze(-1)
        loss = view_loss(z, b.views, b.weights)
        return coef * loss, {
            "losses/goal_aux": float(loss.detach()),
            "losses/goal_aux_balanced_acc": balanced_accuracy(z.detach(), b.views, b.weights),
            "train/view_label_rate": float(b.views.mean()),
        }

    return term


def phase_terms(phase: Phase, ppo: PPOConfig, kickstart: bool, goal_head: nn.Module | None) -> list[Term]:
    """The terms a phase sums, in the order they are added."""
    view = [goal_in_view(goal_head, ppo.goal_aux_coef)] if goal_head is not None else []
    if phase is Phase.IMITATION:
        # Cloning plus the value loss on the returns of what was done (the mixed policy's), so PPO
        # does not start from an untrained critic.
        return [clone("imitation", 1.0), value_objective(ppo.value_coef), *view]
    if phase is Phase.CRITIC_WARMUP:
        return [value_objective(ppo.value_coef)]
    # PPO's loss, held towards the teacher
    return [
        ppo_objective,
        *([stop(ppo.stop_aux_coef)] if ppo.stop_aux_coef > 0 else []),
        *([clone("kickstart", ppo.kickstart_coef)] if kickstart else []),
        *view,
    ]


def compose(terms: Sequence[Term], batch: Minibatch) -> tuple[torch.Tensor, dict[str, float]]:
    """The terms' losses summed in order, and their metrics merged (names are distinct across a phase's terms)."""
    total: torch.Tensor | None = None
    metrics: dict[str, float] = {}
    for term in terms:
        loss, found = term(batch)
        total = loss if total is None else total + loss
        metrics.update(found)
    assert total is not None, "a phase has at least one term"
    return total, metrics
