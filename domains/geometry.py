"""Pure geometry of navigation: the agent's motion, collisions, the occupancy grid, geodesics,
and line-of-sight. Everything reads rectangles and numbers, never a simulator, so the same
rules hold in every domain and every function can be tested alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

# Rectangles are float arrays of shape (N, 4): x0, y0, x1, y1.
Rects = np.ndarray


@dataclass(frozen=True)
class Motion:
    """The agent's action geometry (ProcTHOR / AI2-THOR defaults)."""

    step: float = 0.25
    turn_deg: int = 30
    look_deg: int = 30
    min_horizon: int = -30  # looking up is a negative horizon, as in AI2-THOR
    max_horizon: int = 60
    radius: float = 0.18

    @property
    def n_headings(self) -> int:
        return 360 // self.turn_deg


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    heading: int  # index; yaw = heading * turn_deg, counter-clockwise from +x
    horizon: int = 0  # degrees, positive looks down


def point_rect_distance(x: float | np.ndarray, y: float | np.ndarray, rects: Rects) -> np.ndarray:
    """Euclidean distance from point(s) to each rectangle (0 inside). Broadcasts (P,1) x (N,)."""
    dx = np.maximum(np.maximum(rects[..., 0] - x, 0.0), x - rects[..., 2])
    dy = np.maximum(np.maximum(rects[..., 1] - y, 0.0), y - rects[..., 3])
    return np.hypot(dx, dy)


def collides(x: float, y: float, rects: Rects, radius: float) -> bool:
    """Whether a disc of `radius` at (x, y) overlaps any rectangle."""
    if len(rects) == 0:
        return False
    return bool(np.min(point_rect_distance(x, y, rects)) < radius)


class Obstacles:
    """Rectangles the agent's disc may not overlap, bucketed for fast exact point queries.

    `collides` gives exactly `collides(x, y, rects, radius)`; the buckets (1 m squares, each
    listing the rectangles whose inflated box touches it) only skip rectangles that are far
    away, which keeps the env step and the expert's search in pure-Python float math.
    """

    def __init__(self, rects: Rects, radius: float, bucket: float = 1.0) -> None:
        self.rects = np.asarray(rects, float).reshape(-1, 4)
        self.radius = radius
        self._bucket = bucket
        self._cells: dict[tuple[int, int], list[tuple[float, float, float, float]]] = {}
        for r in self.rects.tolist():
            for i in range(
                int(np.floor((r[0] - radius) / bucket)), int(np.floor((r[2] + radius) / bucket)) + 1
            ):
                for j in range(
                    int(np.floor((r[1] - radius) / bucket)), int(np.floor((r[3] + radius) / bucket)) + 1
                ):
                    self._cells.setdefault((i, j), []).append(tuple(r))

    def collides(self, x: float, y: float) -> bool:
        r2 = self.radius * self.radius
        for x0, y0, x1, y1 in self._cells.get(
            (math.floor(x / self._bucket), math.floor(y / self._bucket)), ()
        ):
            dx = x0 - x if x < x0 else (x - x1 if x > x1 else 0.0)
            dy = y0 - y if y < y0 else (y - y1 if y > y1 else 0.0)
            if dx * dx + dy * dy < r2:
                return True
        return False


def apply_action(pose: Pose, action: str, motion: Motion, obstacles: Obstacles) -> tuple[Pose, bool]:
    """The pose after `action` and whether the action succeeded (a blocked one leaves it in place)."""
    if action == "MoveAhead":
        yaw = math.radians(pose.heading * motion.turn_deg)
        nx, ny = pose.x + motion.step * math.cos(yaw), pose.y + motion.step * math.sin(yaw)
        # The midpoint check keeps a thin obstacle from being jumped over in one step.
        mx, my = (pose.x + nx) / 2, (pose.y + ny) / 2
        if obstacles.collides(nx, ny) or obstacles.collides(mx, my):
            return pose, False
        return Pose(nx, ny, pose.heading, pose.horizon), True
    if action == "RotateLeft":
        return Pose(pose.x, pose.y, (pose.heading + 1) % motion.n_headings, pose.horizon), True
    if action == "RotateRight":
        return Pose(pose.x, pose.y, (pose.heading - 1) % motion.n_headings, pose.horizon), True
    if action in ("LookUp", "LookDown"):
        h = pose.horizon + (motion.look_deg if action == "LookDown" else -motion.look_deg)
        if h < motion.min_horizon or h > motion.max_horizon:
            return pose, False
        return Pose(pose.x, pose.y, pose.heading, h), True
    if action == "Done":
        return pose, True
    raise ValueError(f"unknown action {action!r}")


@dataclass(frozen=True)
class OccupancyGrid:
    """Free cells for the agent's centre: a cell is free when a disc of the agent's radius fits."""

    origin: tuple[float, float]
    cell: float
    free: np.ndarray  # bool (H, W), row = y, column = x

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.shape
        xs = self.origin[0] + (np.arange(w) + 0.5) * self.cell
        ys = self.origin[1] + (np.arange(h) + 0.5) * self.cell
        return np.meshgrid(xs, ys)

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        c = math.floor((x - self.origin[0]) / self.cell)
        r = math.floor((y - self.origin[1]) / self.cell)
        return min(max(r, 0), self.shape[0] - 1), min(max(c, 0), self.shape[1] - 1)


def build_grid(
    bounds: tuple[float, float, float, float], rects: Rects, radius: float, cell: float = 0.05
) -> OccupancyGrid:
    x0, y0, x1, y1 = bounds
    w, h = int(np.ceil((x1 - x0) / cell)), int(np.ceil((y1 - y0) / cell))
    grid = OccupancyGrid((x0, y0), cell, np.ones((h, w), bool))
    cx, cy = grid.centers()
    free = np.ones((h, w), bool)
    for r in rects:  # one pass a rectangle, over its inflated window only
        c0, c1 = max(int((r[0] - radius - x0) / cell), 0), min(int((r[2] + radius - x0) / cell) + 1, w)
        r0, r1 = max(int((r[1] - radius - y0) / cell), 0), min(int((r[3] + radius - y0) / cell) + 1, h)
        if c0 >= c1 or r0 >= r1:
            continue
        d = point_rect_distance(cx[r0:r1, c0:c1], cy[r0:r1, c0:c1], r)
        free[r0:r1, c0:c1] &= d >= radius
    # Cells outside every room stay free only if the walls enclose them; the border is blocked.
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    return OccupancyGrid((x0, y0), cell, free)


def grid_graph(grid: OccupancyGrid) -> csr_matrix:
    """8-connected graph over free cells; edge weights in metres."""
    h, w = grid.shape
    idx = np.arange(h * w).reshape(h, w)
    rows, cols, wts = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = grid.free[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)]
        b = grid.free[max(0, dr) : h + min(0, dr) or None, max(0, dc) : w + min(0, dc) or None]
        ok = a & b
        if dr and dc:  # no diagonal corner-cutting past a blocked cell
            s1 = grid.free[max(0, -dr) : h - max(0, dr), max(0, dc) : w + min(0, dc) or None]
            s2 = grid.free[max(0, dr) : h + min(0, dr) or None, max(0, -dc) : w - max(0, dc)]
            ok &= s1 & s2
        ia = idx[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)][ok]
        ib = idx[max(0, dr) : h + min(0, dr) or None, max(0, dc) : w + min(0, dc) or None][ok]
        step = np.full(len(ia), grid.cell * np.hypot(dr, dc))
        rows += [ia, ib]
        cols += [ib, ia]
        wts += [step, step]
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    return csr_matrix((v, (r, c)), shape=(h * w, h * w))


def geodesic_field(grid: OccupancyGrid, graph: csr_matrix, targets: np.ndarray) -> np.ndarray:
    """Geodesic distance (m) from every cell to the nearest target cell; inf where unreachable.

    `targets` is a bool (H, W) mask; only its free cells count.
    """
    sources = np.flatnonzero(targets & grid.free)
    if len(sources) == 0:
        return np.full(grid.shape, np.inf)
    dist = dijkstra(graph, directed=False, indices=sources, min_only=True)
    dist = dist.reshape(grid.shape)
    dist[~grid.free] = np.inf
    return dist


def field_at(grid: OccupancyGrid, field: np.ndarray, x: float, y: float) -> float:
    """Field value at a continuous position: its cell, or the best free neighbour when the
    position is free but its cell centre is not (the disc fits, the centre's disc doesn't)."""
    r, c = grid.cell_of(x, y)
    v = field[r, c]
    if np.isfinite(v):
        return float(v)
    win = field[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2]
    return float(win.min())


def line_of_sight(
    eye: tuple[float, float, float],
    target: tuple[float, float, float],
    occluders: Rects,
    tops: np.ndarray,
    spacing: float = 0.02,
) -> bool:
    """Whether the segment eye->target passes no occluder box (footprint rect from floor to top).

    Sampled every `spacing` metres; the last sample is dropped so the target's own box
    does not hide it.
    """
    if len(occluders) == 0:
        return True
    e, t = np.asarray(eye), np.asarray(target)
    n = max(int(np.linalg.norm(t[:2] - e[:2]) / spacing), 2)
    s = np.linspace(0.0, 1.0, n)[1:-1, None]
    pts = e + s * (t - e)
    inside = (
        (pts[:, 0:1] >= occluders[:, 0])
        & (pts[:, 0:1] <= occluders[:, 2])
        & (pts[:, 1:2] >= occluders[:, 1])
        & (pts[:, 1:2] <= occluders[:, 3])
        & (pts[:, 2:3] <= tops)
    )
    return not bool(inside.any())
