"""The seen map and its frontiers (domains/frontier.py) on hand-built grids: 0.1 m cells, so
every expected cell below can be counted by hand."""

from __future__ import annotations

import numpy as np

from domains.frontier import frontiers, opaque_mask, visible_cells
from domains.geometry import OccupancyGrid

CELL = 0.1


def _grid(h: int = 10, w: int = 20) -> OccupancyGrid:
    return OccupancyGrid((0.0, 0.0), CELL, np.ones((h, w), bool))


def test_a_wall_thinner_than_a_cell_is_opaque_and_a_low_box_is_not() -> None:
    grid = _grid()
    rects = np.array([[1.02, 0.0, 1.04, 1.0], [0.3, 0.3, 0.5, 0.5]])  # a 2 cm wall at x=1.02..1.04; a box
    got = opaque_mask(grid, rects, np.array([2.5, 0.5]), eye_height=0.87)
    want = np.zeros(grid.shape, bool)
    want[:, 10] = True  # the wall's column; the 0.5 m box is below the eye
    assert np.array_equal(got, want)


def test_rays_stop_at_the_first_opaque_cell_and_show_it() -> None:
    grid = _grid()
    opaque = np.zeros(grid.shape, bool)
    opaque[:, 10] = True  # a wall at x = 1.0..1.1
    seen = visible_cells(grid, opaque, 0.55, 0.55, yaw_deg=0.0, half_fov_deg=10.0, sight_range=3.0)
    assert seen[5, 5:11].all()  # from the agent's cell to the wall, the wall's cell included
    assert not seen[:, 11:].any()  # nothing behind the wall
    assert not seen[:, :5].any()  # nothing behind the agent: the view faces +x


def test_the_view_is_a_wedge_of_the_field_of_view_and_the_range() -> None:
    grid = _grid(h=41, w=41)
    opaque = np.zeros(grid.shape, bool)
    seen = visible_cells(grid, opaque, 2.05, 2.05, yaw_deg=90.0, half_fov_deg=30.0, sight_range=1.5)
    rows, cols = np.nonzero(seen)
    dx, dy = (cols + 0.5) * CELL - 2.05, (rows + 0.5) * CELL - 2.05
    angle = np.degrees(np.arctan2(dy, dx))
    assert seen[20, 20] and seen[33, 20]  # the agent's cell, and 1.3 m straight ahead (+y)
    assert not seen[37, 20]  # 1.7 m ahead: beyond the range
    # every seen cell lies within the wedge, up to the half diagonal of a cell
    assert np.all(np.hypot(dx, dy) < 1.5 + CELL)
    far = np.hypot(dx, dy) > 0.3  # near the eye a cell's centre can be a few degrees off the rays
    assert np.all(np.abs(angle[far] - 90.0) <= 30.0 + np.degrees(np.arctan2(CELL, np.hypot(dx, dy)[far])))


def test_frontiers_are_seen_free_cells_next_to_unseen_ones() -> None:
    free = np.ones((6, 8), bool)
    seen = np.zeros((6, 8), bool)
    seen[:, :4] = True  # the left half seen
    labels = frontiers(seen, free, min_cells=1)
    want = np.zeros((6, 8), bool)
    want[:, 3] = True  # the seen column that borders the unseen half
    assert np.array_equal(labels > 0, want)
    assert labels.max() == 1  # one frontier, 8-connected


def test_a_frontier_must_be_free_and_small_pieces_are_dropped() -> None:
    free = np.ones((6, 8), bool)
    seen = np.zeros((6, 8), bool)
    seen[:, :4] = True
    free[:, 3] = False  # the border column is not free (a given-up frontier, or furniture)...
    free[2, 3] = True  # ...but for one cell
    labels = frontiers(seen, free, min_cells=1)
    assert np.array_equal(np.argwhere(labels > 0), [[2, 3]])
    assert frontiers(seen, free, min_cells=2).max() == 0  # a one-cell piece is dropped


def test_an_unseen_wall_counts_as_unknown() -> None:
    """The frontier reads nothing of the house it has not seen: an unseen wall next to a seen
    cell makes that cell a frontier, exactly as open floor would."""
    free = np.ones((6, 8), bool)
    seen = np.zeros((6, 8), bool)
    seen[:, :4] = True
    wall_free = free.copy()
    wall_free[:, 4] = False  # a wall just past the seen half, which nothing has seen
    assert np.array_equal(frontiers(seen, free, min_cells=1), frontiers(seen, wall_free, min_cells=1))


def test_the_eye_cell_never_blocks_its_own_rays() -> None:
    grid = _grid()
    opaque = np.zeros(grid.shape, bool)
    opaque[5, 5] = True  # the agent stands in a tall object's box
    seen = visible_cells(grid, opaque, 0.55, 0.55, yaw_deg=0.0, half_fov_deg=10.0, sight_range=1.0)
    assert seen[5, 5:15].all()


def test_a_box_edge_on_a_cell_boundary_covers_no_cell_past_it() -> None:
    grid = _grid()
    got = opaque_mask(grid, np.array([[1.0, 0.0, 1.1, 1.0]]), np.array([2.5]), eye_height=0.87)
    assert np.array_equal(np.nonzero(got.any(axis=0))[0], [10])  # x 1.0..1.1 is column 10 only, not 11
