"""XGradCAM (Fu et al. 2020), the paper's choice: where in the frame a layer's activations drove a decision.

For activations A (N, K, h, w) of the target layer and the gradients G of the target score
with respect to them, channel k weighs

    w_k = sum_ij G_kij * A_kij / (sum_ij A_kij + eps)

and the map is ReLU(sum_k w_k A_k), scaled to [0, 1] per frame; the same weights as
pytorch-grad-cam's (`pytorch_grad_cam/xgrad_cam.py`, `get_cam_weights`). Written here because
that package imports torchvision when it is imported (`pytorch_grad_cam/utils/image.py`,
`sess.py`), and torchvision installs here only beside torch 2.14.1, not the default CPU 2.13.0.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F

EPS = 1e-7


def xgradcam(
    score: Callable[[torch.Tensor], torch.Tensor],
    layer: nn.Module,
    x: torch.Tensor,
    size: tuple[int, int] | None = None,
) -> torch.Tensor:
    """(N, h, w) maps in [0, 1] (or upsampled to `size`) of `layer`'s activations for `score(x)` (N,),
    each frame's own target (e.g. the logit of the action it chose)."""
    captured: dict[str, torch.Tensor] = {}

    def keep(_m: nn.Module, _inp: object, out: torch.Tensor) -> None:
        out.retain_grad()
        captured["a"] = out

    handle = layer.register_forward_hook(keep)
    try:
        with torch.enable_grad():
            # a graph to the layer even where every weight before it is frozen
            target = score(x.detach().requires_grad_(True))
            if "a" not in captured:
                raise ValueError("the target layer was not run by the score function")
            target.sum().backward()  # frames are independent, so each frame's gradient is its own score's
    finally:
        handle.remove()
    a, g = captured["a"].detach(), captured["a"].grad
    if g is None:
        raise ValueError("no gradient reached the target layer: does the score depend on it?")
    weights = (g * a / (a.sum(dim=(2, 3), keepdim=True) + EPS)).sum(dim=(2, 3))  # (N, K)
    cam = F.relu((weights[:, :, None, None] * a).sum(1))  # (N, h, w)
    if size is not None:
        cam = F.interpolate(cam[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]
    peak = cam.flatten(1).max(1).values.clamp(min=EPS)
    return cam / peak[:, None, None]
