"""Hand-computed checks of the evaluation metrics in domains.metrics."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from domains.metrics import (
    EpisodeRecord,
    action_histogram,
    curvature_profile,
    invalid_action_pct,
    sel,
    spl,
    success_rate,
    summarize,
    trajectory_curvature,
)

SQRT2, SQRT3 = math.sqrt(2.0), math.sqrt(3.0)


# --- success rate, SPL, SEL -------------------------------------------------------------------


def test_success_rate() -> None:
    assert success_rate([True, False, True, True]) == pytest.approx(0.75)
    assert success_rate([False, False]) == 0.0
    assert success_rate([]) == 0.0


def test_spl_hand_case() -> None:
    # 2/max(2,4) = 0.5; failure 0; 4/max(4,4) = 1  ->  1.5 / 3
    assert spl([1, 0, 1], [2.0, 3.0, 4.0], [4.0, 3.0, 4.0]) == pytest.approx(0.5)
    # A path shorter than the "shortest" (rounding) is capped at 1, not rewarded above it.
    assert spl([True], [2.0], [1.5]) == pytest.approx(1.0)


def test_spl_zero_distance() -> None:
    # Spawned at the goal: max(l, p) = 0; a success counts 1, a failure 0.
    assert spl([True, False], [0.0, 0.0], [0.0, 0.0]) == pytest.approx(0.5)


def test_sel_hand_case() -> None:
    # 5/max(5,20) = 0.25; failure 0; 10/max(10,10) = 1  ->  1.25 / 3
    assert sel([1, 0, 1], [5, 3, 10], [20, 3, 10]) == pytest.approx(1.25 / 3)
    assert sel([True], [0], [0]) == pytest.approx(1.0)


def test_empty_rates_are_zero() -> None:
    assert spl([], [], []) == 0.0
    assert sel([], [], []) == 0.0
    assert invalid_action_pct([], []) == 0.0


@pytest.mark.parametrize(
    "call",
    [
        lambda: spl([1, 0], [1.0], [1.0, 2.0]),
        lambda: sel([1], [1, 2], [1, 2]),
        lambda: invalid_action_pct([0, 1], [3]),
    ],
)
def test_mismatched_lengths_raise(call) -> None:
    with pytest.raises(ValueError, match="differ in length"):
        call()


# --- invalid actions, histogram ---------------------------------------------------------------


def test_invalid_action_pct() -> None:
    assert invalid_action_pct([1, 0, 3], [10, 5, 5]) == pytest.approx(20.0)  # 100 * 4 / 20
    assert invalid_action_pct([0], [0]) == 0.0
    with pytest.raises(ValueError, match="invalid"):
        invalid_action_pct([5], [3])


def test_action_histogram() -> None:
    names = ["MoveAhead", "RotateLeft", "Done"]
    hist = action_histogram([[0, 0, 1, 2], [0, 2]], names)
    assert list(hist) == names
    assert hist == pytest.approx({"MoveAhead": 3 / 6, "RotateLeft": 1 / 6, "Done": 2 / 6})
    assert sum(hist.values()) == pytest.approx(1.0)
    assert action_histogram([], names) == {n: 0.0 for n in names}
    assert action_histogram([[], []], names) == {n: 0.0 for n in names}


def test_action_histogram_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="outside"):
        action_histogram([[0, 3]], ["a", "b", "c"])
    with pytest.raises(ValueError, match="duplicate"):
        action_histogram([[0]], ["a", "a"])


# --- curvature --------------------------------------------------------------------------------


def test_straight_line_has_zero_curvature() -> None:
    line = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
    assert trajectory_curvature(line) == 0.0


def test_right_angle_three_points() -> None:
    # (0,0) (1,0) (1,1).  np.gradient: dx = [1, .5, 0], dy = [0, .5, 1];
    # ddx = [-.5, -.5, -.5], ddy = [.5, .5, .5].
    # k0 = (1*.5 - 0)/1 = .5;  k1 = (.25 + .25)/.5**1.5 = sqrt2;  k2 = (0 + .5)/1 = .5
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(curvature_profile(xy), [0.5, SQRT2, 0.5])
    assert trajectory_curvature(xy) == pytest.approx((1 + SQRT2) / 3)


def test_right_angle_five_points() -> None:
    # x = [0,1,2,2,2], y = [0,0,0,1,2]: dx = [1,1,.5,0,0], dy = [0,0,.5,1,1];
    # ddx = [0,-.25,-.5,-.25,0], ddy = [0,.25,.5,.25,0]  ->  k = [0, .25, sqrt2, .25, 0]
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 2.0]])
    np.testing.assert_allclose(curvature_profile(xy), [0.0, 0.25, SQRT2, 0.25, 0.0], atol=1e-12)
    assert trajectory_curvature(xy) == pytest.approx((0.5 + SQRT2) / 5)


def test_hexagon_on_unit_circle() -> None:
    # 7 points z_j = e^{i j 60deg} (a closed unit-step hexagon, R = 1, theta = 60deg).
    # Interior (central differences both times, j = 2..4): d = i sin(t) z_j,
    # dd = -sin(t)^2 z_j  ->  k = 1/R = 1.
    # j = 0, 6 (one-sided d): k = cos(t/2) / (2R) = sqrt3/4.
    # j = 1, 5 (one-sided term inside dd): k = (sin^2 t + 1 - cos t) / (2R sin^2 t)
    #   = (3/4 + 1/2) / (3/2) = 5/6.
    angles = np.deg2rad(60.0 * np.arange(7))
    xy = np.c_[np.cos(angles), np.sin(angles)]
    expected = [SQRT3 / 4, 5 / 6, 1, 1, 1, 5 / 6, SQRT3 / 4]
    np.testing.assert_allclose(curvature_profile(xy), expected, rtol=1e-12)
    assert trajectory_curvature(xy) == pytest.approx((SQRT3 / 2 + 5 / 3 + 3) / 7)
    # Curvature is 1/length: the same hexagon at radius 2 gives half.
    assert trajectory_curvature(2 * xy) == pytest.approx((SQRT3 / 2 + 5 / 3 + 3) / 14)


def test_circle_interior_is_one_over_radius() -> None:
    r = 3.0
    angles = np.deg2rad(15.0 * np.arange(20))
    k = curvature_profile(r * np.c_[np.cos(angles), np.sin(angles)])
    np.testing.assert_allclose(k[2:-2], 1 / r, rtol=1e-12)


def test_turn_direction_sign_and_absolute_mean() -> None:
    # S-curve (0,0) (1,0) (1,1) (2,1): left then right turn.
    # dx = [1,.5,.5,1], dy = [0,.5,.5,0]; ddx = [-.5,-.25,.25,.5], ddy = [.5,.25,-.25,-.5]
    # k = [.5, 1/sqrt2, -1/sqrt2, -.5]: signed mean 0, |k| mean (1 + sqrt2)/4.
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [2.0, 1.0]])
    np.testing.assert_allclose(curvature_profile(xy), [0.5, 1 / SQRT2, -1 / SQRT2, -0.5])
    assert trajectory_curvature(xy) == pytest.approx((1 + SQRT2) / 4)
    # A right turn is the mirror of a left turn: same |k|.
    left = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert trajectory_curvature(left * [1, -1]) == pytest.approx(trajectory_curvature(left))


def test_steps_without_motion_are_dropped() -> None:
    # Same right angle with rotations, a blocked move and Done in between (repeated positions,
    # one off by less than the 1e-9 tolerance).
    xy = np.array([[0, 0], [0, 0], [1, 0], [1, 0], [1, 1e-12], [1, 0], [1, 1], [1, 1]], dtype=float)
    assert trajectory_curvature(xy) == pytest.approx((1 + SQRT2) / 3)


@pytest.mark.parametrize(
    "xy",
    [
        np.zeros((0, 2)),
        np.zeros(0),
        np.array([[1.0, 2.0]]),
        np.array([[0.0, 0.0], [1.0, 0.0]]),
        np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 0.0]]),  # 2 distinct positions
    ],
)
def test_short_trajectories_have_zero_curvature(xy: np.ndarray) -> None:
    assert trajectory_curvature(xy) == 0.0


def test_reversal_is_finite() -> None:
    # A -> B -> A: central difference at B is 0, so k is undefined there and skipped.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert trajectory_curvature(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])) == 0.0


def test_curvature_rejects_bad_shape() -> None:
    with pytest.raises(ValueError, match="shape"):
        trajectory_curvature(np.array([0.0, 1.0, 2.0]))


# --- records and summary ----------------------------------------------------------------------

NAMES = ["MoveAhead", "RotateLeft", "Done"]


def _records() -> list[EpisodeRecord]:
    turn = EpisodeRecord(  # succeeds along the 3-point right angle (rotation in between)
        success=True,
        length=4,
        path_length=2.0,
        shortest_path=1.5,
        shortest_length=2,
        positions=((0, 0), (1, 0), (1, 0), (1, 1), (1, 1)),
        invalid=0,
        actions=(0, 1, 0, 2),
        goal="Apple",
    )
    blocked = EpisodeRecord(  # one move, one blocked move, gives up
        success=False,
        length=3,
        path_length=1.0,
        shortest_path=3.0,
        shortest_length=5,
        positions=((0, 0), (1, 0), (1, 0), (1, 0)),
        invalid=1,
        actions=(0, 0, 2),
        goal="Bed",
    )
    return [turn, blocked]


def test_summarize_two_records() -> None:
    out = summarize(_records(), NAMES)
    assert out["episodes"] == 2
    assert out["success_rate"] == pytest.approx(0.5)
    assert out["episode_length"] == pytest.approx(3.5)  # (4 + 3) / 2
    assert out["spl"] == pytest.approx(0.375)  # (1.5 / max(1.5, 2) + 0) / 2
    assert out["sel"] == pytest.approx(0.25)  # (2 / max(2, 4) + 0) / 2
    assert out["curvature"] == pytest.approx((1 + SQRT2) / 6)  # ((1+sqrt2)/3 + 0) / 2
    assert out["invalid_action_pct"] == pytest.approx(100 / 7)  # 1 of 7 actions
    assert out["action_histogram"] == pytest.approx({"MoveAhead": 4 / 7, "RotateLeft": 1 / 7, "Done": 2 / 7})


def test_summarize_empty() -> None:
    out = summarize([], NAMES)
    assert out["episodes"] == 0
    for key in ("success_rate", "episode_length", "spl", "sel", "curvature", "invalid_action_pct"):
        assert out[key] == 0.0
    assert out["action_histogram"] == {n: 0.0 for n in NAMES}


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"actions": (0, 2)}, "actions"),
        ({"positions": ((0, 0), (1, 0))}, "positions"),
        ({"invalid": 5}, "invalid"),
    ],
)
def test_record_rejects_inconsistent_counts(changes: dict, message: str) -> None:
    base = dict(
        success=False,
        length=3,
        path_length=1.0,
        shortest_path=3.0,
        shortest_length=5,
        positions=((0, 0), (1, 0), (1, 0), (1, 0)),
        invalid=1,
        actions=(0, 0, 2),
    )
    with pytest.raises(ValueError, match=message):
        EpisodeRecord(**{**base, **changes})
