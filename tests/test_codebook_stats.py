"""Codebook usage statistics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from transfer.codebook_stats import (
    dead_codes,
    perplexity,
    summarize_usage,
    usage,
    usage_drift,
    usage_grid,
)


def _one_hot(k: int, i: int) -> np.ndarray:
    u = np.zeros(k)
    u[i] = 1.0
    return u


# --- usage ---------------------------------------------------------------------------------


def test_usage_means_over_all_leading_axes() -> None:
    # (T=2, B=2, K=3): the four rows average to (0.25+0.5+0+0.25, ...)/4.
    probs = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]])
    np.testing.assert_allclose(usage(probs), [0.5, 0.25, 0.25])
    np.testing.assert_allclose(usage(np.array([0.2, 0.8])), [0.2, 0.8])  # a single row is itself


def test_usage_sums_to_one_for_float32_probs() -> None:
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(64, 8, 256)).astype(np.float32)
    probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    u = usage(probs)
    assert u.shape == (256,)
    assert u.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    "bad", [np.float64(1.0), np.zeros((3, 0)), np.zeros((0, 4)), np.array([[-1.0, 2.0]])]
)
def test_usage_rejects_bad_shapes_and_values(bad: np.ndarray) -> None:
    with pytest.raises(ValueError) as e:
        usage(bad)
    assert "\n" not in str(e.value)


# --- perplexity ----------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2, 7, 256])
def test_perplexity_of_uniform_is_k(k: int) -> None:
    assert perplexity(np.full(k, 1.0 / k)) == pytest.approx(k)


def test_perplexity_of_one_hot_is_one() -> None:
    assert perplexity(_one_hot(256, 17)) == pytest.approx(1.0)  # 0*log0 = 0, no NaN


def test_perplexity_two_codes_by_hand() -> None:
    # H = -(0.75 ln 0.75 + 0.25 ln 0.25) = 0.562335...; exp(H) = 1.754765...
    h = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
    assert perplexity(np.array([0.75, 0.25])) == pytest.approx(math.exp(h))
    assert perplexity(np.array([0.75, 0.25])) == pytest.approx(1.7547654, abs=1e-6)
    # counts are normalised
    assert perplexity(np.array([3.0, 1.0, 0.0])) == pytest.approx(1.7547654, abs=1e-6)


# --- dead codes ----------------------------------------------------------------------------


def test_dead_codes_default_threshold_is_one_percent_of_uniform() -> None:
    k = 100  # threshold 0.01 / 100 = 1e-4
    u = np.zeros(k)  # codes 0-2 unused: dead
    u[3] = 0.9e-4  # just under 1% of uniform: dead
    u[4] = 1.1e-4  # just over: alive
    u[5:] = (1 - u[3] - u[4]) / 95  # already sums to 1, so normalising changes nothing
    assert dead_codes(u) == 4
    assert dead_codes(np.full(256, 1 / 256)) == 0
    assert dead_codes(_one_hot(256, 0)) == 255


def test_dead_codes_explicit_threshold() -> None:
    u = np.array([0.5, 0.3, 0.15, 0.05])
    assert dead_codes(u, threshold=0.2) == 2
    assert dead_codes(u, threshold=0.05) == 0  # strictly below
    assert dead_codes(u, threshold=0.0) == 0
    with pytest.raises(ValueError, match="threshold"):
        dead_codes(u, threshold=-1.0)


# --- usage drift ---------------------------------------------------------------------------


def test_usage_drift_identical_is_zero_and_disjoint_is_one() -> None:
    u = np.array([0.1, 0.2, 0.3, 0.4])
    assert usage_drift(u, u) == pytest.approx(0.0, abs=1e-12)
    assert usage_drift(np.array([0.5, 0.5, 0, 0]), np.array([0, 0, 0.5, 0.5])) == pytest.approx(1.0)
    assert usage_drift(_one_hot(256, 0), _one_hot(256, 1)) == pytest.approx(1.0)


def test_usage_drift_by_hand_and_symmetric() -> None:
    # p = (1, 0), q = (0.5, 0.5), m = (0.75, 0.25):
    # KL(p||m) = log2(1/0.75) = 0.415037; KL(q||m) = 0.5 log2(0.5/0.75) + 0.5 log2(0.5/0.25) = 0.207519
    # JS = (0.415037 + 0.207519) / 2 = 0.311278
    p, q = np.array([1.0, 0.0]), np.array([0.5, 0.5])
    expected = (math.log2(1 / 0.75) + 0.5 * math.log2(0.5 / 0.75) + 0.5 * math.log2(2.0)) / 2
    assert usage_drift(p, q) == pytest.approx(expected)
    assert usage_drift(p, q) == pytest.approx(0.3112781, abs=1e-6)
    rng = np.random.default_rng(1)
    a, b = rng.dirichlet(np.ones(256)), rng.dirichlet(np.ones(256))
    assert usage_drift(a, b) == pytest.approx(usage_drift(b, a))
    assert 0.0 < usage_drift(a, b) < 1.0


@pytest.mark.parametrize(
    ("a", "b", "match"),
    [
        (np.full(4, 0.25), np.full(5, 0.2), "same number of codes"),
        (np.zeros(4), np.full(4, 0.25), "sums to 0"),
        (np.array([0.5, np.nan]), np.array([0.5, 0.5]), "NaN"),
        (np.full((2, 2), 0.25), np.full(4, 0.25), "1-D"),
    ],
)
def test_usage_drift_validates(a: np.ndarray, b: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match) as e:
        usage_drift(a, b)
    assert "\n" not in str(e.value)


# --- grid and summary ----------------------------------------------------------------------


def test_usage_grid_square_k_is_row_major() -> None:
    u = np.arange(256, dtype=float)
    g = usage_grid(u)
    assert g.shape == (16, 16)
    assert g[0, 15] == 15 and g[1, 0] == 16 and g[15, 15] == 255
    assert not np.isnan(g).any()


@pytest.mark.parametrize(
    ("k", "shape"), [(1, (1, 1)), (2, (1, 2)), (10, (3, 4)), (17, (4, 5)), (200, (14, 15))]
)
def test_usage_grid_pads_non_square_k_with_nan(k: int, shape: tuple[int, int]) -> None:
    g = usage_grid(np.arange(k, dtype=float))
    assert g.shape == shape
    np.testing.assert_array_equal(g.ravel()[:k], np.arange(k))
    assert np.isnan(g.ravel()[k:]).all() and np.isnan(g).sum() == shape[0] * shape[1] - k


def test_summarize_usage_keys_and_values() -> None:
    s = summarize_usage(np.array([0.5, 0.5, 0.0, 0.0]))
    assert set(s) == {"codebook/perplexity", "codebook/dead_codes", "codebook/max_usage"}
    assert s["codebook/perplexity"] == pytest.approx(2.0)
    assert s["codebook/dead_codes"] == 2.0
    assert s["codebook/max_usage"] == pytest.approx(0.5)
    assert all(isinstance(v, float) for v in s.values())
