"""The masked GRU (transfer/learn/gru.py) computes what nn.GRU computes, gradients included."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from transfer.learn.gru import masked_gru

T, B, I, H = 12, 3, 7, 5  # noqa: E741 - time, batch, input, hidden: the GRU papers' names


def _reference(
    gru: nn.GRU, x: torch.Tensor, h0: torch.Tensor, masks: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """nn.GRU one step at a time, the state multiplied by masks[t] before step t."""
    h, outs = h0.unsqueeze(0), []
    for t in range(x.shape[0]):
        out, h = gru(x[t : t + 1], h * masks[t].view(1, -1, 1))
        outs.append(out)
    return torch.cat(outs), h.squeeze(0)


def _grads(fn, gru: nn.GRU, x: torch.Tensor, h0: torch.Tensor, masks: torch.Tensor) -> list[torch.Tensor]:
    x, h0 = x.clone().requires_grad_(True), h0.clone().requires_grad_(True)
    gru.zero_grad(set_to_none=True)
    out, last = fn(gru, x, h0, masks)
    weights = torch.linspace(-1, 1, out.numel()).view_as(out)  # a loss that weighs every output differently
    ((out * weights).sum() + (last**2).sum()).backward()
    return [out.detach(), last.detach(), x.grad, h0.grad, *(p.grad for p in gru.parameters())]


@pytest.mark.parametrize("seed", [0, 1])
def test_outputs_and_every_gradient_match_nn_gru(seed: int) -> None:
    torch.manual_seed(seed)
    gru = nn.GRU(I, H)
    x, h0 = torch.randn(T, B, I), torch.randn(B, H)
    masks = torch.ones(T, B)
    masks[0, 1] = masks[4, 0] = masks[5, 2] = masks[9, 0] = 0.0  # episode starts, env 1 at the first step
    ours, ref = _grads(masked_gru, gru, x, h0, masks), _grads(_reference, gru, x, h0, masks)
    names = ["output", "last state", "d input", "d h0", *(n for n, _ in gru.named_parameters())]
    for name, a, b in zip(names, ours, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5, msg=lambda m, name=name: f"{name}: {m}")


def test_nothing_flows_across_an_episode_start() -> None:
    torch.manual_seed(2)
    gru = nn.GRU(I, H)
    x, h0 = torch.randn(T, B, I, requires_grad=True), torch.randn(B, H, requires_grad=True)
    masks = torch.ones(T, B)
    masks[6, :] = 0.0  # every env starts an episode at step 6
    out, _ = masked_gru(gru, x, h0, masks)
    out[6:].sum().backward()
    assert torch.count_nonzero(x.grad[:6]) == 0 and torch.count_nonzero(h0.grad) == 0
    assert torch.count_nonzero(x.grad[6:]) > 0


def test_a_frozen_gru_still_passes_gradients_to_its_input() -> None:
    # Adaptation freezes the GRU (group `policy`) but trains what feeds it.
    torch.manual_seed(3)
    gru = nn.GRU(I, H).requires_grad_(False)
    x = torch.randn(T, B, I, requires_grad=True)
    out, _ = masked_gru(gru, x, torch.zeros(B, H), torch.ones(T, B))
    out.sum().backward()
    assert x.grad is not None and torch.count_nonzero(x.grad) > 0
    assert all(p.grad is None for p in gru.parameters())


def test_other_gru_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="one-layer"):
        masked_gru(nn.GRU(I, H, num_layers=2), torch.zeros(T, B, I), torch.zeros(B, H), torch.ones(T, B))
