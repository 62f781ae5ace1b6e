"""Codebook usage statistics: how evenly a policy spreads its attention over the K latent codes.

The paper (appendix, "codebook collapse") compares the mean code probability P in R^K of models
with and without dropout, reshaped to 16 x 16 for K = 256. These are the numbers behind such a
figure, as pure numpy functions over arrays that the caller has already moved off the GPU:

    probs (T, B, K) --usage--> u (K,) --perplexity / dead_codes / usage_drift / usage_grid--> numbers, grids

A usage vector `u` is a distribution over codes. Functions that take one accept any non-negative
vector with a positive sum and normalise it first, so raw counts of argmax codes work as well.
"""

from __future__ import annotations

import math

import numpy as np

DEAD_FRACTION = 0.01  # a code is dead below 1% of the usage it would get if all K were used equally


def _as_distribution(u: np.ndarray, name: str = "usage") -> np.ndarray:
    """`u` as a float64 vector summing to 1; one-line ValueError if it cannot be one."""
    a = np.asarray(u, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array of K code usages, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has NaN or infinite entries")
    if np.any(a < 0):
        raise ValueError(f"{name} has negative entries (min {a.min():.3g})")
    total = a.sum()
    if total <= 0:
        raise ValueError(f"{name} sums to 0; it must have some mass")
    return a / total


def usage(probs: np.ndarray) -> np.ndarray:
    """Mean code probability over all leading axes of a (..., K) array; the result (K,) sums to 1.

    Renormalised after the mean, because probabilities logged in float16/32 (or after a top-k
    ablation) sum to 1 only up to rounding, and the statistics below assume an exact simplex.
    """
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] == 0:
        raise ValueError(f"probs must have a last axis of K codes, got shape {p.shape}")
    if p.size == 0:
        raise ValueError(f"probs has no rows to average, shape {p.shape}")
    return _as_distribution(p.reshape(-1, p.shape[-1]).mean(axis=0), "mean of probs")


def perplexity(u: np.ndarray) -> float:
    """exp(entropy) of a usage distribution, natural log: K for uniform use of K codes, 1 for one code.

    Reads as "the number of codes in effective use", so it compares across codebook sizes.
    """
    p = _as_distribution(u)
    nz = p[p > 0]  # 0 * log 0 = 0: unused codes add no entropy
    return float(math.exp(-np.sum(nz * np.log(nz))))


def dead_codes(u: np.ndarray, threshold: float | None = None) -> int:
    """The number of codes whose mean usage is below `threshold`.

    Default threshold: DEAD_FRACTION / K = 0.01 / K, i.e. 1% of the usage each code would get
    under perfectly uniform use (3.9e-5 for K = 256). Relative to K, so "dead" means the same
    for every codebook size; exact zeros would miss codes that softmax keeps barely alive.
    """
    p = _as_distribution(u)
    t = DEAD_FRACTION / p.size if threshold is None else float(threshold)
    if not (math.isfinite(t) and t >= 0):
        raise ValueError(f"threshold must be a finite number >= 0, got {threshold}")
    return int(np.count_nonzero(p < t))


def usage_drift(u_source: np.ndarray, u_target: np.ndarray) -> float:
    """Jensen-Shannon divergence, in bits, between two usage distributions over the same K codes.

    0 for identical usage, 1 for disjoint sets of codes, symmetric and always finite (unlike KL,
    which is infinite when the target uses a code the source never did) - so it can say how far
    adaptation to a new domain moved the codebook usage away from pretraining.
    """
    p = _as_distribution(u_source, "u_source")
    q = _as_distribution(u_target, "u_target")
    if p.size != q.size:
        raise ValueError(f"usage_drift needs the same number of codes, got K={p.size} and K={q.size}")
    m = (p + q) / 2

    def kl_to_m(a: np.ndarray) -> float:
        nz = a > 0  # where a > 0, m >= a/2 > 0, so the log is defined
        return float(np.sum(a[nz] * np.log2(a[nz] / m[nz])))

    js = (kl_to_m(p) + kl_to_m(q)) / 2
    return min(max(js, 0.0), 1.0)  # rounding can step a hair outside [0, 1]


def usage_grid(u: np.ndarray) -> np.ndarray:
    """The K usages row-major in a near-square 2-D grid: 16 x 16 for K = 256.

    Columns = ceil(sqrt(K)), rows = ceil(K / columns); cells past K are NaN so a heatmap can show
    them as padding rather than as unused codes. Not renormalised: cells are the values given.
    """
    a = np.asarray(u, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"usage must be a non-empty 1-D array of K code usages, got shape {a.shape}")
    k = a.size
    cols = math.isqrt(k)
    if cols * cols < k:  # integer sqrt: float sqrt can round 256 to 15.999...
        cols += 1
    rows = math.ceil(k / cols)
    grid = np.full(rows * cols, np.nan)
    grid[:k] = a
    return grid.reshape(rows, cols)


def summarize_usage(u: np.ndarray) -> dict[str, float]:
    """Scalars to log next to train/ and eval/ metrics: perplexity, dead-code count, largest usage."""
    p = _as_distribution(u)
    return {
        "codebook/perplexity": perplexity(p),
        "codebook/dead_codes": float(dead_codes(p)),
        "codebook/max_usage": float(p.max()),
    }
