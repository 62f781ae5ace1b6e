"""A masked GRU over a whole rollout, with a hand-written backward: nn.GRU's equations and weights.

Why not nn.GRU: on the CPU its backward runs through autograd one time step at a time, and every
step computes and accumulates its own weight gradients (a (3H, B) x (B, H) product and a
(3H, H) add per step). With a rollout's small batch (B = 16 envs) those per-step weight updates
were most of a PPO update's time. Here the backward loop does only what is sequential (the
gradient flowing into the previous hidden state); the weight and input gradients are then three
large matrix products over all T * B rows at once. The masks (0 where an episode starts) are
applied inside the loop, so a rollout with many episode boundaries is still one call.

Same parameters as `nn.GRU(input_size, hidden_size, num_layers=1)` (gate order r, z, n), so
checkpoints and freezing are unchanged; `tests/test_gru.py` checks outputs and every gradient
against nn.GRU run stretch by stretch.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class _MaskedGRU(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, x: Tensor, h0: Tensor, masks: Tensor, w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor
    ) -> tuple[Tensor, Tensor]:
        t_len, b, _ = x.shape
        hid = h0.shape[1]
        # all input projections: one product
        gi = torch.addmm(b_ih, x.reshape(t_len * b, -1), w_ih.t()).view(t_len, b, 3 * hid)
        out = x.new_empty(t_len, b, hid)
        prev = x.new_empty(t_len, b, hid)  # the (masked) state each step started from
        gates = x.new_empty(t_len, b, 3 * hid)  # r, z, n after their nonlinearities
        hn = x.new_empty(t_len, b, hid)  # W_hn h + b_hn, which r multiplies
        h = h0
        w_hh_t = w_hh.t()
        for t in range(t_len):
            h = h * masks[t].unsqueeze(1)
            prev[t] = h
            gh = torch.addmm(b_hh, h, w_hh_t)
            rz = torch.sigmoid(gi[t, :, : 2 * hid] + gh[:, : 2 * hid])
            r, z = rz[:, :hid], rz[:, hid:]
            n = torch.tanh(gi[t, :, 2 * hid :] + r * gh[:, 2 * hid :])
            h = n + z * (h - n)  # (1 - z) * n + z * h
            out[t] = h
            gates[t, :, : 2 * hid] = rz
            gates[t, :, 2 * hid :] = n
            hn[t] = gh[:, 2 * hid :]
        ctx.save_for_backward(x, masks, w_ih, w_hh, prev, gates, hn)
        return out, h

    @staticmethod
    def backward(ctx, d_out: Tensor, d_last: Tensor | None) -> tuple:
        x, masks, w_ih, w_hh, prev, gates, hn = ctx.saved_tensors
        t_len, b, hid = prev.shape
        d_gi = x.new_empty(t_len, b, 3 * hid)  # gradients of the gates' pre-activations, input side
        d_gh = x.new_empty(t_len, b, 3 * hid)  # and hidden side (they differ only in the n gate)
        dh = torch.zeros_like(prev[0]) if d_last is None else d_last.clone()
        for t in range(t_len - 1, -1, -1):
            if d_out is not None:
                dh = dh + d_out[t]
            r, z, n = gates[t, :, :hid], gates[t, :, hid : 2 * hid], gates[t, :, 2 * hid :]
            hp = prev[t]
            d_an = dh * (1 - z) * (1 - n * n)
            d_ar = d_an * hn[t] * r * (1 - r)
            d_az = dh * (hp - n) * z * (1 - z)
            d_gi[t, :, :hid], d_gi[t, :, hid : 2 * hid], d_gi[t, :, 2 * hid :] = d_ar, d_az, d_an
            d_gh[t, :, :hid], d_gh[t, :, hid : 2 * hid], d_gh[t, :, 2 * hid :] = d_ar, d_az, d_an * r
            # through h = ... + z * hp, and hp = h_{t-1} * mask
            dh = (dh * z + d_gh[t] @ w_hh) * masks[t].unsqueeze(1)
        need = ctx.needs_input_grad
        rows_gi, rows_gh = d_gi.view(t_len * b, -1), d_gh.view(t_len * b, -1)
        dx = (rows_gi @ w_ih).view_as(x) if need[0] else None
        dw_ih = rows_gi.t() @ x.reshape(t_len * b, -1) if need[3] else None
        dw_hh = rows_gh.t() @ prev.view(t_len * b, hid) if need[4] else None
        db_ih = rows_gi.sum(0) if need[5] else None
        db_hh = rows_gh.sum(0) if need[6] else None
        return dx, dh if need[1] else None, None, dw_ih, dw_hh, db_ih, db_hh


def masked_gru(gru: nn.GRU, x: Tensor, h0: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
    """x (T, B, I), h0 (B, H), masks (T, B) -> outputs (T, B, H), last state (B, H).

    The state is multiplied by masks[t] before step t (0: an episode starts there).
    """
    if gru.num_layers != 1 or gru.bidirectional or gru.batch_first or not gru.bias:
        raise ValueError("masked_gru supports a one-layer, unidirectional, sequence-first GRU with biases")
    dtype = x.dtype
    if torch.is_autocast_enabled(
        x.device.type
    ):  # under autocast, run in its dtype: inputs and weights cast alike
        dtype = torch.get_autocast_dtype(x.device.type)
    w = [p.to(dtype) for p in (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)]
    return _MaskedGRU.apply(x.to(dtype), h0.to(dtype), masks.to(dtype), *w)
