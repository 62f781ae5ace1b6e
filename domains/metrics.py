"""ObjectNav evaluation metrics: pure functions over finished episodes, so every agent and every
domain is scored by the same arithmetic and each number can be checked by hand.

SR, SPL (Anderson et al. 2018), SEL (Success weighted by Episode Length) and trajectory curvature
follow "Selective Visual Representations Improve Convergence and Generalization for Embodied AI"
(ICLR 2024); invalid-action rate and the action histogram expose how an agent fails.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

_STILL = 1e-9  # positions closer than this (m) are the same place: the agent did not move


@dataclass(frozen=True)
class EpisodeRecord:
    """What one finished episode leaves behind; enough to recompute every metric later."""

    success: bool
    length: int  # e_i: actions taken, Done included
    path_length: float  # p_i: metres actually travelled
    shortest_path: float  # l_i: shortest possible path (m) to a success state
    shortest_length: int  # w_i: expert's episode length (actions, Done included)
    positions: tuple[tuple[float, float], ...]  # (x, y) at start and after every action
    invalid: int  # actions that failed (blocked moves, looks past the clamp)
    actions: tuple[int, ...]  # action indices taken
    goal: str = ""  # goal category name
    house: int | None = None  # house seed, to group results per house

    def __post_init__(self) -> None:
        # A record whose counts disagree would silently skew every rate computed from it.
        if len(self.actions) != self.length:
            raise ValueError(f"EpisodeRecord: length={self.length} but {len(self.actions)} actions")
        if len(self.positions) != self.length + 1:
            raise ValueError(
                f"EpisodeRecord: length={self.length} needs {self.length + 1} positions (start + one per action), got {len(self.positions)}"
            )
        if not 0 <= self.invalid <= self.length:
            raise ValueError(f"EpisodeRecord: invalid={self.invalid} not in [0, {self.length}]")


def _same_length(fn: str, **seqs: Sequence) -> int:
    """Per-episode sequences must align; a silent zip-truncation would corrupt the mean."""
    sizes = {name: len(s) for name, s in seqs.items()}
    if len(set(sizes.values())) > 1:
        detail = ", ".join(f"{name} has {n}" for name, n in sizes.items())
        raise ValueError(f"{fn}: sequences differ in length ({detail})")
    return next(iter(sizes.values()), 0)


def _weighted_success(successes: Sequence[bool], best: Sequence[float], got: Sequence[float]) -> float:
    """1/N sum S_i b_i / max(b_i, g_i): credit for success, discounted by inefficiency."""
    s, b, g = (np.asarray(v, dtype=float) for v in (successes, best, got))
    if s.size == 0:
        return 0.0
    denom = np.maximum(b, g)
    # Already at the goal (nothing to travel, nothing travelled): a success is perfectly efficient.
    ratio = np.divide(b, denom, out=np.ones_like(b), where=denom > 0)
    return float(np.mean((s != 0) * ratio))


def success_rate(successes: Sequence[bool]) -> float:
    """Fraction of episodes that succeeded (0.0 for none, so empty runs do not crash reports)."""
    return float(np.mean(np.asarray(successes, dtype=bool))) if len(successes) else 0.0


def spl(successes: Sequence[bool], shortest: Sequence[float], taken: Sequence[float]) -> float:
    """Success weighted by Path Length: 1/N sum S_i l_i / max(l_i, p_i), in metres."""
    _same_length("spl", successes=successes, shortest=shortest, taken=taken)
    return _weighted_success(successes, shortest, taken)


def sel(successes: Sequence[bool], shortest_lengths: Sequence[int], lengths: Sequence[int]) -> float:
    """Success weighted by Episode Length: 1/N sum S_i w_i / max(w_i, e_i), in actions.

    Unlike SPL it also charges for turns and looks, which cost time but no distance.
    """
    _same_length("sel", successes=successes, shortest_lengths=shortest_lengths, lengths=lengths)
    return _weighted_success(successes, shortest_lengths, lengths)


def curvature_profile(xy: np.ndarray) -> np.ndarray:
    """Signed curvature k = (x' y'' - y' x'') / (x'^2 + y'^2)^(3/2) at each distinct position.

    Steps without motion (rotations, looks, blocked moves, Done) are dropped first: there the
    formula is 0/0, and the metric is about the shape of the path travelled. Derivatives are
    np.gradient over the collapsed sequence (unit spacing: per move; one-sided at the ends).
    Points where the velocity vanishes (an exact reversal A, B, A) have no defined direction
    and are omitted. Fewer than 3 distinct positions give an empty profile.
    """
    pts = np.asarray(xy, dtype=float)
    if pts.size == 0:
        return np.zeros(0)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"curvature: expected an (N, 2) array of x, y; got shape {pts.shape}")
    moved = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > _STILL]
    pts = pts[moved]
    if len(pts) < 3:
        return np.zeros(0)
    dx, dy = np.gradient(pts[:, 0]), np.gradient(pts[:, 1])
    ddx, ddy = np.gradient(dx), np.gradient(dy)
    speed2 = dx * dx + dy * dy
    ok = speed2 > _STILL**2
    return (dx * ddy - dy * ddx)[ok] / speed2[ok] ** 1.5


def trajectory_curvature(xy: np.ndarray) -> float:
    """Mean |k| over the travelled path (see curvature_profile); 0.0 if it has < 3 positions.

    The absolute value keeps left and right turns from cancelling: the paper reads higher values
    as more rotation, i.e. a less direct search.
    """
    k = curvature_profile(xy)
    return float(np.mean(np.abs(k))) if k.size else 0.0


def invalid_action_pct(invalid: Sequence[int], lengths: Sequence[int]) -> float:
    """Percent of all actions that failed: 100 * total invalid / total actions (0 if none)."""
    _same_length("invalid_action_pct", invalid=invalid, lengths=lengths)
    bad, total = int(np.sum(invalid)), int(np.sum(lengths))
    if bad > total:
        raise ValueError(f"invalid_action_pct: {bad} invalid actions out of only {total}")
    return 100.0 * bad / total if total else 0.0


def action_histogram(actions: Iterable[Sequence[int]], names: Sequence[str]) -> dict[str, float]:
    """Fraction of all actions (pooled over episodes) per action name; all zeros if none."""
    if len(set(names)) != len(names):
        raise ValueError(f"action_histogram: duplicate action names in {list(names)}")
    flat = np.fromiter((a for ep in actions for a in ep), dtype=np.int64)
    if flat.size and (flat.min() < 0 or flat.max() >= len(names)):
        raise ValueError(f"action_histogram: action index outside [0, {len(names)})")
    counts = np.bincount(flat, minlength=len(names)).astype(float)
    frac = counts / flat.size if flat.size else counts
    return {name: float(f) for name, f in zip(names, frac)}


def summarize(records: Sequence[EpisodeRecord], action_names: Sequence[str]) -> dict[str, float | int | dict]:
    """Every metric for a set of episodes, as one flat dict ready for a table or JSON."""
    succ = [r.success for r in records]
    lengths = [r.length for r in records]
    curv = [trajectory_curvature(np.asarray(r.positions, dtype=float)) for r in records]
    return {
        "episodes": len(records),
        "success_rate": success_rate(succ),
        "episode_length": float(np.mean(lengths)) if records else 0.0,
        "spl": spl(succ, [r.shortest_path for r in records], [r.path_length for r in records]),
        "sel": sel(succ, [r.shortest_length for r in records], lengths),
        "curvature": float(np.mean(curv)) if records else 0.0,
        "invalid_action_pct": invalid_action_pct([r.invalid for r in records], lengths),
        "action_histogram": action_histogram((r.actions for r in records), action_names),
    }
