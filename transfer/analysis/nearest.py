"""Nearest-neighbour retrieval in an embedding space, and the query choice, as pure functions.

Frames are compared by cosine similarity (Euclidean distance of L2-normalised vectors): E, Ê and
the compact code space differ in scale by orders of magnitude, and the angle is what a linear
read-out downstream (the GRU's input weights) sees first. Codes as queries are compared in the
compact space itself (the mix of codes, before upsampling), where the codes live.
"""

from __future__ import annotations

import numpy as np


def nearest(embeddings: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) indices into `embeddings` (N, D) of each query's (Q, D) k most similar rows, most similar first (cosine)."""
    e = embeddings / np.maximum(np.linalg.norm(embeddings, axis=1, keepdims=True), 1e-12)
    q = queries / np.maximum(np.linalg.norm(queries, axis=1, keepdims=True), 1e-12)
    sim = q @ e.T
    # A stable sort on the negated similarity: ties keep index order, so a frame's own row comes first among exact copies.
    return np.argsort(-sim, axis=1, kind="stable")[:, :k]


def nearest_euclidean(embeddings: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """(Q, k) indices of each query's k nearest rows by Euclidean distance (the codes' own space)."""
    d = ((queries[:, None, :] - embeddings[None, :, :]) ** 2).sum(-1)
    return np.argsort(d, axis=1, kind="stable")[:, :k]


def choose_queries(in_view: np.ndarray, count: int, seed: int) -> np.ndarray:
    """`count` frame indices drawn by `seed`: half with the goal in view, half without (fewer if a side has fewer)."""
    rng = np.random.default_rng(seed)
    seen, unseen = np.flatnonzero(in_view), np.flatnonzero(~in_view)
    half = count // 2
    a = rng.choice(seen, min(half + count % 2, len(seen)), replace=False) if len(seen) else np.array([], int)
    b = (
        rng.choice(unseen, min(count - len(a), len(unseen)), replace=False)
        if len(unseen)
        else np.array([], int)
    )
    return np.concatenate([a, b]).astype(int)


def agreement(found: np.ndarray, queries: np.ndarray, labels: np.ndarray) -> float:
    """The share of the neighbours `found` (Q, k) that carry their query's label (`labels` (N,), `queries` (Q,) indices)."""
    return float((labels[found] == labels[queries][:, None]).mean())
