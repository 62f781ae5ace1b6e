"""What an agent has seen of a house, as a grid, and the frontiers of it (pure).

A frontier-exploring teacher (transfer/learn/teacher.py) keeps a `seen` mask on the house's occupancy
grid: the cells its camera's rays have reached, stopped by anything opaque at camera height.
Frontiers are the free cells it has seen that border cells it has not: the places to walk to
next (Yamauchi 1997). Every function here reads arrays and numbers, never a simulator.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from domains.geometry import OccupancyGrid, Rects

SIGHT_RANGE_M = 3.0  # how far a ray marks cells seen; at 64 px a goal further away is a few pixels
RAY_SPACING_DEG = 1.0  # at 3 m, 1 degree apart is 5.2 cm: about one 5 cm cell, so no gaps between rays
MIN_FRONTIER_CELLS = 5  # smaller frontier pieces are slivers between rays or behind a chair leg


def opaque_mask(grid: OccupancyGrid, rects: Rects, tops: np.ndarray, eye_height: float) -> np.ndarray:
    """Cells that any part of a box at least as tall as the eye covers: they stop a ray.

    A cell counts when the box overlaps it at all, not only its centre, so a wall thinner than a
    cell still stops every ray (the rays sample every half cell).
    """
    h, w = grid.shape
    out = np.zeros((h, w), bool)
    ox, oy, cell = grid.origin[0], grid.origin[1], grid.cell
    for (x0, y0, x1, y1), top in zip(np.asarray(rects, float).reshape(-1, 4), np.asarray(tops, float)):
        if top < eye_height:
            continue
        # The last cell a box reaches: one whose edge it only touches is not covered.
        c0, r0 = math.floor((x0 - ox) / cell), math.floor((y0 - oy) / cell)
        c1, r1 = max(math.ceil((x1 - ox) / cell) - 1, c0), max(math.ceil((y1 - oy) / cell) - 1, r0)
        c0, c1, r0, r1 = max(c0, 0), min(c1, w - 1), max(r0, 0), min(r1, h - 1)
        if c0 <= c1 and r0 <= r1:
            out[r0 : r1 + 1, c0 : c1 + 1] = True
    return out


def visible_cells(
    grid: OccupancyGrid,
    opaque: np.ndarray,
    x: float,
    y: float,
    yaw_deg: float,
    half_fov_deg: float,
    sight_range: float = SIGHT_RANGE_M,
    ray_spacing_deg: float = RAY_SPACING_DEG,
) -> np.ndarray:
    """Bool mask of the cells the rays from (x, y) reach within the horizontal field of view.

    A ray marks each cell it passes and the first opaque cell it meets, and stops there.
    """
    n_rays = max(int(round(2 * half_fov_deg / ray_spacing_deg)) + 1, 2)
    yaws = np.radians(yaw_deg + np.linspace(-half_fov_deg, half_fov_deg, n_rays))[:, None]
    dist = np.arange(0.0, sight_range, grid.cell / 2)[None, :]
    cols = np.floor((x + dist * np.cos(yaws) - grid.origin[0]) / grid.cell).astype(int)
    rows = np.floor((y + dist * np.sin(yaws) - grid.origin[1]) / grid.cell).astype(int)
    h, w = grid.shape
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    rows, cols = np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)
    # The eye's own cell never stops its rays (a tall object the agent may stand in, as a lamp's box).
    hit = (opaque[rows, cols] & (dist >= grid.cell)) | ~inside
    # A sample is seen when no earlier sample on its ray was opaque: the opaque one itself shows.
    before = np.cumsum(hit, axis=1) - hit
    seen = (before == 0) & inside
    out = np.zeros((h, w), bool)
    out[rows[seen], cols[seen]] = True
    return out


def frontiers(seen: np.ndarray, free: np.ndarray, min_cells: int = MIN_FRONTIER_CELLS) -> np.ndarray:
    """Label image of the frontiers: seen cells of `free` with an unseen 4-neighbour, grouped
    8-connected; pieces under `min_cells` are dropped. 0 is no frontier, 1.. a frontier.

    Unseen means only that: a wall nobody has seen yet is as unknown as open floor."""
    unknown = ~seen
    near_unknown = np.zeros_like(unknown)
    near_unknown[1:, :] |= unknown[:-1, :]
    near_unknown[:-1, :] |= unknown[1:, :]
    near_unknown[:, 1:] |= unknown[:, :-1]
    near_unknown[:, :-1] |= unknown[:, 1:]
    cells = seen & free & near_unknown
    labels, n = ndimage.label(cells, structure=np.ones((3, 3), bool))
    if n == 0:
        return labels
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    keep = sizes >= min_cells
    keep[0] = False
    relabel = np.zeros(n + 1, int)
    relabel[keep] = np.arange(1, int(keep.sum()) + 1)
    return relabel[labels]
