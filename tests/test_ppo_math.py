"""GAE and the PPO loss against hand-computed values."""

from __future__ import annotations

import pytest
import torch

from transfer.learn.ppo.gae import compute_gae
from transfer.learn.ppo.loss import LossCoefs, ppo_loss


def test_gae_matches_hand_computation() -> None:
    # One env, 3 steps, episode ends at t=1; gamma 0.9, lambda 0.5.
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [1.0], [1.5], [2.0]])
    d = torch.tensor([[0.0], [1.0], [0.0]])
    adv, ret = compute_gae(r, v, d, gamma=0.9, lam=0.5)
    d2 = 3 + 0.9 * 2.0 - 1.5  # bootstrap from the value after the rollout
    d1 = 2 - 1.0  # episode ended: no bootstrap
    d0 = 1 + 0.9 * 1.0 - 0.5
    a1 = d1
    a0 = d0 + 0.9 * 0.5 * a1
    assert torch.allclose(adv[:, 0], torch.tensor([a0, a1, d2]))
    assert torch.allclose(ret, adv + v[:-1])


def test_gae_lambda_one_is_discounted_return_minus_value() -> None:
    r = torch.ones(4, 2)
    v = torch.zeros(5, 2)
    adv, _ = compute_gae(r, v, torch.zeros(4, 2), gamma=0.5, lam=1.0)
    assert torch.allclose(adv[0], torch.full((2,), 1 + 0.5 + 0.25 + 0.125))


def test_gae_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="T \\+ 1"):
        compute_gae(torch.zeros(3, 1), torch.zeros(3, 1), torch.zeros(3, 1), 0.9, 0.9)


def test_ppo_loss_clips_the_ratio() -> None:
    old = torch.zeros(2)
    new = torch.log(torch.tensor([1.5, 0.5]))  # ratios 1.5 and 0.5
    adv = torch.tensor([1.0, -1.0])
    terms = ppo_loss(
        new,
        old,
        adv,
        torch.zeros(2),
        torch.zeros(2),
        torch.zeros(2),
        LossCoefs(clip=0.2, value_coef=0.5, entropy_coef=0.0),
    )
    # min(1.5*1, 1.2*1) = 1.2 ; min(0.5*-1, 0.8*-1) = -0.8 -> mean 0.2, loss -0.2
    assert terms.policy.item() == pytest.approx(-0.2)
    assert terms.clip_fraction.item() == 1.0


def test_ppo_loss_value_and_entropy_terms() -> None:
    z = torch.zeros(3)
    terms = ppo_loss(
        z,
        z,
        z,
        torch.tensor([0.0, 1.0, 2.0]),
        torch.tensor([1.0, 1.0, 1.0]),
        torch.full((3,), 2.0),
        LossCoefs(clip=0.1, value_coef=0.5, entropy_coef=0.01),
    )
    assert terms.value.item() == pytest.approx(0.5 * (1 + 0 + 1) / 3)
    assert terms.total.item() == pytest.approx(0.5 * terms.value.item() - 0.01 * 2.0)


def test_the_clipped_value_loss_matches_a_hand_computation() -> None:
    """allenact's clipped value loss (the paper's PPO): the new value may move at most `clip` from the
    rollout's; per element the larger of the clipped and unclipped squared errors counts."""
    z = torch.zeros(4)
    old = torch.tensor([0.0, 0.0, 1.0, 1.0])
    new = torch.tensor([0.5, 0.05, 0.5, 1.2])
    ret = torch.tensor([1.0, 1.0, 0.0, 1.0])
    coefs = LossCoefs(clip=0.1, value_coef=0.5, entropy_coef=0.0, value_clip=True)
    terms = ppo_loss(z, z, z, new, ret, z, coefs, old_values=old)
    # element 0: moved 0.5 -> clipped to 0.1; errors (1-0.5)^2 = 0.25 and (1-0.1)^2 = 0.81: 0.81
    # element 1: moved 0.05, inside the clip; both errors (1-0.05)^2 = 0.9025
    # element 2: moved -0.5 -> 0.9; errors (0-0.5)^2 = 0.25 and (0-0.9)^2 = 0.81: 0.81
    # element 3: moved +0.2 -> 1.1; errors (1-1.2)^2 = 0.04 and (1-1.1)^2 = 0.01: 0.04
    assert terms.value.item() == pytest.approx(0.5 * (0.81 + 0.9025 + 0.81 + 0.04) / 4)
    # the gradient flows only where the unclipped error is the larger (elements 1 and 3)
    new = new.clone().requires_grad_(True)
    ppo_loss(z, z, z, new, ret, z, coefs, old_values=old).value.backward()
    assert torch.allclose(new.grad, torch.tensor([0.0, -(1 - 0.05), 0.0, 1.2 - 1.0]) / 4)
    unclipped = ppo_loss(z, z, z, new.detach(), ret, z, LossCoefs(0.1, 0.5, 0.0), old_values=old)
    assert unclipped.value.item() == pytest.approx(0.5 * (0.25 + 0.9025 + 0.25 + 0.04) / 4)
    with pytest.raises(ValueError, match="old_values"):
        ppo_loss(z, z, z, new.detach(), ret, z, coefs)


def test_the_stop_loss_is_class_balanced_bce_on_the_done_probability() -> None:
    import math

    from domains.task import ACTIONS
    from transfer.learn.ppo.loss import DONE, stop_loss

    assert DONE == ACTIONS.index("Done")
    p_done = torch.tensor([0.5, 0.2, 0.1, 0.9])
    rest = (1 - p_done) / 5
    probs = rest[:, None].repeat(1, 6)
    probs[:, DONE] = p_done
    labels = torch.tensor([1.0, 0.0, 0.0, 0.0])
    got = stop_loss(probs.log(), labels)
    by_hand = 0.5 * -math.log(0.5) + 0.5 * -(math.log(0.8) + math.log(0.9) + math.log(0.1)) / 3
    assert float(got) == pytest.approx(by_hand, rel=1e-5)
    weights = torch.tensor([1.0, 1.0, 0.0, 0.0])  # padding rows weigh nothing
    assert float(stop_loss(probs.log(), labels, weights)) == pytest.approx(
        0.5 * -math.log(0.5) + 0.5 * -math.log(0.8), rel=1e-5
    )
    assert float(stop_loss(probs.log(), torch.zeros(4))) == pytest.approx(
        -(math.log(0.5) + math.log(0.8) + math.log(0.9) + math.log(0.1)) / 4, rel=1e-5
    )


def test_the_goal_in_view_loss_is_class_balanced_bce_on_the_heads_logit() -> None:
    import math

    from transfer.learn.ppo.loss import balanced_accuracy, view_loss

    logits = torch.tensor([0.0, math.log(4.0), -math.log(4.0), math.log(9.0)])  # sigmoid: 0.5, 0.8, 0.2, 0.9
    labels = torch.tensor([1.0, 1.0, 0.0, 0.0])
    by_hand = 0.5 * -(math.log(0.5) + math.log(0.8)) / 2 + 0.5 * -(math.log(0.8) + math.log(0.1)) / 2
    assert float(view_loss(logits, labels)) == pytest.approx(by_hand, rel=1e-5)
    weights = torch.tensor([1.0, 0.0, 1.0, 0.0])  # padding rows weigh nothing
    assert float(view_loss(logits, labels, weights)) == pytest.approx(
        0.5 * -math.log(0.5) + 0.5 * -math.log(0.8), rel=1e-5
    )
    # logit > 0 predicts "in view": positives 1 of 2 right (0.0 is not > 0), negatives 1 of 2.
    assert balanced_accuracy(logits, labels) == pytest.approx(0.5)
    assert balanced_accuracy(torch.tensor([1.0, 2.0, -1.0, -3.0]), labels) == 1.0
    # no negatives: counts 1
    assert balanced_accuracy(torch.tensor([1.0, -2.0]), torch.tensor([1.0, 1.0])) == pytest.approx(
        (0.5 + 1.0) / 2
    )


def test_the_clone_loss_is_the_teachers_actions_negative_log_probability() -> None:
    import math

    from transfer.learn.ppo.loss import clone_loss

    probs = torch.tensor([[0.5, 0.25, 0.25], [0.1, 0.8, 0.1], [0.6, 0.3, 0.1]])
    labels = torch.tensor([0, 2, 1])  # the teacher's: the student's favourite only in the first state
    loss, agree = clone_loss(probs.log(), labels)
    assert float(loss) == pytest.approx(-(math.log(0.5) + math.log(0.1) + math.log(0.3)) / 3, rel=1e-6)
    assert agree == pytest.approx(1 / 3)
    loss, agree = clone_loss(probs.log(), labels, torch.tensor([1.0, 1.0, 0.0]))  # the last row is padding
    assert float(loss) == pytest.approx(
        -(math.log(0.5) + math.log(0.1)) / 2, rel=1e-6
    ) and agree == pytest.approx(0.5)
