"""Pure geometry: collisions, motion, geodesics, line of sight, on hand-made cases."""

from __future__ import annotations

import numpy as np

from domains.geometry import (
    Motion,
    Obstacles,
    Pose,
    apply_action,
    build_grid,
    collides,
    field_at,
    geodesic_field,
    grid_graph,
    line_of_sight,
)


def test_bucketed_obstacles_agree_with_exact_check() -> None:
    rng = np.random.default_rng(0)
    lo = rng.uniform(0, 8, (30, 2))
    rects = np.concatenate([lo, lo + rng.uniform(0.05, 1.5, (30, 2))], axis=1)
    obs = Obstacles(rects, 0.18)
    pts = rng.uniform(-1, 10, (3000, 2))
    assert all(obs.collides(x, y) == collides(x, y, rects, 0.18) for x, y in pts)


def test_blocked_move_stays_and_rotations_wrap() -> None:
    m = Motion()
    wall = Obstacles(np.array([[1.0, -5.0, 1.1, 5.0]]), m.radius)
    p = Pose(0.5, 0.0, 0)
    q, ok = apply_action(p, "MoveAhead", m, wall)
    assert ok and np.isclose(q.x, 0.75)
    r, ok = apply_action(q, "MoveAhead", m, wall)  # 1.0 - 0.18 < 1.0: blocked
    assert not ok and r == q
    assert apply_action(p, "RotateRight", m, wall)[0].heading == 11
    assert apply_action(Pose(0, 0, 11), "RotateLeft", m, wall)[0].heading == 0


def test_look_clamps_at_30_up_and_60_down() -> None:
    m, none = Motion(), Obstacles(np.zeros((0, 4)), 0.18)
    p = Pose(0, 0, 0, 0)
    for expected in (30, 60):
        p, ok = apply_action(p, "LookDown", m, none)
        assert ok and p.horizon == expected
    assert apply_action(p, "LookDown", m, none) == (p, False)
    up, ok = apply_action(Pose(0, 0, 0, 0), "LookUp", m, none)
    assert ok and up.horizon == -30
    assert apply_action(up, "LookUp", m, none) == (up, False)


def test_geodesic_goes_around_a_wall() -> None:
    """A 4 x 2 m box with a wall from the bottom up to y=1.5 at x=2: the way round is longer."""
    bounds = (0.0, 0.0, 4.0, 2.0)
    rects = np.array([[1.95, 0.0, 2.05, 1.5]])
    grid = build_grid(bounds, rects, radius=0.1, cell=0.05)
    graph = grid_graph(grid)
    cx, cy = grid.centers()
    target = (np.abs(cx - 3.5) < 0.03) & (np.abs(cy - 0.5) < 0.03)
    field = geodesic_field(grid, graph, target)
    d = field_at(grid, field, 0.5, 0.5)
    # Up to the gap (y >= 1.6 clears the wall's end plus radius) and back down: >= 2 * hypot(1.5, 1.1).
    assert d >= 2 * np.hypot(1.45, 1.05)
    assert d <= 2 * np.hypot(1.5, 1.15) * 1.09  # 8-connected grid paths are at most ~8% longer
    # Straight line on the target's side of the wall.
    assert np.isclose(field_at(grid, field, 3.5, 1.5), 1.0, atol=0.06)


def test_unreachable_cells_are_infinite() -> None:
    rects = np.array([[1.95, 0.0, 2.05, 2.0]])  # full-height wall
    grid = build_grid((0, 0, 4, 2), rects, 0.1)
    cx, cy = grid.centers()
    field = geodesic_field(grid, grid_graph(grid), (cx > 3) & (cy > 0.5) & (cy < 1.5))
    assert np.isinf(field_at(grid, field, 0.5, 1.0))


def test_line_of_sight_blocked_by_a_tall_box_but_not_a_low_one() -> None:
    eye, target = (0.0, 0.0, 0.87), (2.0, 0.0, 0.8)
    box = np.array([[0.9, -0.2, 1.1, 0.2]])
    assert not line_of_sight(eye, target, box, np.array([1.0]))
    assert line_of_sight(eye, target, box, np.array([0.5]))
