"""Linear probes: what a linear read-out of an embedding can tell, fitted on some frames and
scored on others. Pure functions of tensors and arrays; the labels are the caller's.

Three kinds of task, as in the paper's Table 4:

    multilabel  (N, L) 0/1: one sigmoid unit a label (object presence, goal presence)
    binary      (N,) 0/1: one sigmoid unit (goal visibility)
    multiclass  (N,) 0..K-1: a softmax over K classes (distance to goal, 5 bins)

The probe is logistic regression on the embedding standardised with the fitting frames' mean and
standard deviation, with a small L2 penalty, fitted full-batch by L-BFGS: deterministic, and for
a convex loss the optimum does not depend on a learning rate to tune.

Scores, and why:
- multilabel: exact-match accuracy (every label of a frame right: the strictest reading of
  "accuracy", and the only one near the paper's 0.05-0.36) and micro F1, which pools every
  (frame, label) decision. Macro F1 would weigh a category seen in a handful of frames as much as
  the floor lamp seen in thousands; micro F1 is what the many absent labels cannot inflate
  either, unlike accuracy per label.
- binary: accuracy, and F1 of the positive class (the rare "Done would succeed").
- multiclass: accuracy, and macro F1 over the classes (5 bins: each distance band counts alike).
Each score comes with a 95% bootstrap interval over the scored frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch.nn import functional as F

Kind = Literal["multilabel", "binary", "multiclass"]
L2 = 1e-3  # on the standardised inputs: mild, so a linearly decodable label still scores near 1
MAX_ITER = 200
BOOTSTRAP = 1000


@dataclass(frozen=True)
class ProbeScore:
    accuracy: float
    f1: float
    accuracy_ci: tuple[float, float]
    f1_ci: tuple[float, float]
    scored: int  # frames scored
    positives: (
        float  # the fraction of positive labels among the scored (multiclass: of the most common class)
    )


def fit_probe(
    x: torch.Tensor, y: torch.Tensor, kind: Kind, classes: int = 0, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Logistic regression of `y` on `x` (N, D): (weight, bias, mean, std) of the standardised probe."""
    mean, std = x.mean(0), x.std(0).clamp(min=1e-6)
    z = ((x - mean) / std).double()
    outputs = classes if kind == "multiclass" else (y.shape[1] if kind == "multilabel" else 1)
    g = torch.Generator().manual_seed(seed)
    w = (torch.randn(z.shape[1], outputs, generator=g, dtype=torch.float64) * 0.01).requires_grad_()
    b = torch.zeros(outputs, dtype=torch.float64, requires_grad=True)
    target = y.long() if kind == "multiclass" else y.double().reshape(len(y), -1)
    opt = torch.optim.LBFGS([w, b], max_iter=MAX_ITER, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        logits = z @ w + b
        loss = (
            F.cross_entropy(logits, target)
            if kind == "multiclass"
            else F.binary_cross_entropy_with_logits(logits, target)
        )
        loss = loss + L2 * w.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach(), b.detach(), mean, std


def predict(
    probe: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], x: torch.Tensor, kind: Kind
) -> np.ndarray:
    """The probe's decisions on `x`: (N, L) bool, (N,) bool, or (N,) class indices."""
    w, b, mean, std = probe
    logits = ((x - mean) / std).double() @ w + b
    if kind == "multiclass":
        return logits.argmax(1).numpy()
    decided = (logits > 0).numpy()
    return decided if kind == "multilabel" else decided[:, 0]


def _f1(tp: float, fp: float, fn: float) -> float:
    return 2 * tp / (2 * tp + fp + fn) if tp + fp + fn > 0 else 1.0


def scores(pred: np.ndarray, y: np.ndarray, kind: Kind, classes: int = 0) -> tuple[float, float]:
    """(accuracy, F1) as the module's docstring defines them for `kind`."""
    if kind == "multilabel":
        p, t = pred.astype(bool), y.astype(bool)
        return float(np.all(p == t, axis=1).mean()), _f1(
            float((p & t).sum()), float((p & ~t).sum()), float((~p & t).sum())
        )
    if kind == "binary":
        p, t = pred.astype(bool), y.astype(bool)
        return float((p == t).mean()), _f1(float((p & t).sum()), float((p & ~t).sum()), float((~p & t).sum()))
    per_class = [
        _f1(
            float(((pred == c) & (y == c)).sum()),
            float(((pred == c) & (y != c)).sum()),
            float(((pred != c) & (y == c)).sum()),
        )
        for c in range(classes)
    ]
    return float((pred == y).mean()), float(np.mean(per_class))


def score_probe(pred: np.ndarray, y: np.ndarray, kind: Kind, classes: int = 0, seed: int = 0) -> ProbeScore:
    """The scores with 95% bootstrap intervals over the scored frames."""
    acc, f1 = scores(pred, y, kind, classes)
    rng = np.random.default_rng(seed)
    draws = np.array(
        [
            scores(pred[i], y[i], kind, classes)
            for i in (rng.integers(0, len(y), len(y)) for _ in range(BOOTSTRAP))
        ]
    )
    lo, hi = np.percentile(draws, [2.5, 97.5], axis=0)
    if kind == "multiclass":
        positives = float(np.bincount(y.astype(int), minlength=classes).max() / len(y))
    else:
        positives = float(np.asarray(y, dtype=float).mean())
    return ProbeScore(acc, f1, (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1])), len(y), positives)
