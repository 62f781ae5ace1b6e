"""A cost-to-go table over the motion lattice: the expert's next action at any pose, in microseconds.

The A* expert (`domains.expert`) plans one start at a time, 20-500 ms each. An imitation
teacher is asked for the best action at every state an agent visits, and a learning agent
leaves the plan at most steps, so a teacher that replans is the cost of the whole warm-up.
This table is computed once per (house, goal) by one backward Dijkstra over the lattice
states (grid cell, heading), from the states where Done succeeds, with the expert's own costs
(a turn 1, a move `move_cost`, Done and the looks it needs at the end). Looking it up is a
few array reads.

The lattice is the scene's occupancy grid (5 cm cells): a move from a cell's centre lands in
the cell its 0.25 m step reaches, so the table is the true cost-to-go up to that snapping (at
most half a cell a step). The table is therefore used as A*'s heuristic
(`ObjectNavEnv.teacher_plan`), not followed greedily: the search keeps the real motion model
and the expert's goal test, and with a nearly exact heuristic it expands little more than the
path. (Followed greedily, the snapped table looped in 1 of 5 episodes: a move the table allows
can be blocked from the real, off-centre position.)
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from domains.expert import DISTANCE_MARGIN, VIEW_MARGIN_DEG
from domains.navscene import SUCCESS_DISTANCE, NavScene


def _clear_lines(
    eyes: np.ndarray,
    target: tuple[float, float, float],
    occluders: np.ndarray,
    tops: np.ndarray,
    spacing: float = 0.02,
) -> np.ndarray:
    """`geometry.line_of_sight` for many eyes (N, 3) at once: the same samples per segment, grouped by their count."""
    clear = np.ones(len(eyes), bool)
    if len(occluders) == 0 or len(eyes) == 0:
        return clear
    t = np.asarray(target, float)
    counts = np.maximum((np.linalg.norm(t[:2] - eyes[:, :2], axis=1) / spacing).astype(int), 2)
    for n in np.unique(counts):
        rows = np.flatnonzero(counts == n)
        s = np.linspace(0.0, 1.0, n)[1:-1]  # (S,), as line_of_sight: the eye and the target's own end dropped
        if len(s) == 0:
            continue
        pts = eyes[rows, None, :] + s[None, :, None] * (t - eyes[rows, None, :])  # (R, S, 3)
        px, py, pz = (pts[..., i, None] for i in range(3))  # (R, S, 1) against (M,)
        inside = (
            (px >= occluders[:, 0])
            & (px <= occluders[:, 2])
            & (py >= occluders[:, 1])
            & (py <= occluders[:, 3])
            & (pz <= tops)
        )
        clear[rows] = ~inside.any(axis=(1, 2))
    return clear


def goal_states(scene: NavScene, category: str, half_fov_deg: float) -> np.ndarray:
    """(headings, H, W) float: the cost of finishing (looks + Done) where Done succeeds from a cell centre; inf elsewhere.

    The expert's own goal test (`expert.view_horizon`: in reach, centre in view with its margin
    at the horizon nearest level, clear line of sight), vectorised over cells and headings.
    """
    m, grid = scene.motion, scene.grid
    cost = np.full((m.n_headings, *grid.shape), np.inf)
    cx, cy = grid.centers()
    h = scene.camera_height
    # nearest level first
    horizons = np.array(sorted(range(m.min_horizon, m.max_horizon + 1, m.look_deg), key=abs))
    yaw = np.radians(np.arange(m.n_headings) * m.turn_deg)[None, :, None]  # (1, K, 1)
    pitch = np.radians(horizons)[None, None, :]  # (1, 1, Z)
    lim = math.tan(math.radians(half_fov_deg - VIEW_MARGIN_DEG))
    finish = np.abs(horizons) // m.look_deg + 1  # looks to that horizon, then Done
    for inst in scene.instances.get(category, []):
        (x0, y0, z0), (x1, y1, z1) = inst.lo, inst.hi
        dz = max(z0 - h, 0.0, h - z1)
        dx = np.maximum(np.maximum(x0 - cx, 0.0), cx - x1)
        dy = np.maximum(np.maximum(y0 - cy, 0.0), cy - y1)
        rr, cc = np.nonzero(
            grid.free & (np.sqrt(dx * dx + dy * dy + dz * dz) <= SUCCESS_DISTANCE - DISTANCE_MARGIN)
        )
        keep = scene.occluder_ids != inst.object_id
        eyes = np.stack([cx[rr, cc], cy[rr, cc], np.full(len(rr), h)], axis=1)
        seen = _clear_lines(eyes, inst.center, scene.occluders[keep], scene.occluder_tops[keep])
        rr, cc, eyes = rr[seen], cc[seen], eyes[seen]
        tx, ty, tz = inst.center
        vx, vy, vz = (tx - eyes[:, 0])[:, None, None], (ty - eyes[:, 1])[:, None, None], tz - h
        # (N, K, Z)
        depth = vx * np.cos(yaw) * np.cos(pitch) + vy * np.sin(yaw) * np.cos(pitch) - vz * np.sin(pitch)
        right = vx * np.sin(yaw) - vy * np.cos(yaw)
        up = vx * np.cos(yaw) * np.sin(pitch) + vy * np.sin(yaw) * np.sin(pitch) + vz * np.cos(pitch)
        ok = (depth > 0.05) & (np.abs(right) <= lim * depth) & (np.abs(up) <= lim * depth)
        first = ok.argmax(axis=2)  # the first horizon in nearest-level order that sees it
        cells_cost = np.where(ok.any(axis=2), finish[first], np.inf)  # (N, K)
        cost[:, rr, cc] = np.minimum(cost[:, rr, cc], cells_cost.T)
    return cost


def lattice_graph(scene: NavScene, move_cost: float) -> csr_matrix:
    """The reversed lattice graph: edge v -> u for each action u -> v.

    Node (k, r, c) is index k * H * W + r * W + c. A move is kept when the landing cell and
    the midpoint's cell are free, as the motion model checks the landing point and the midpoint.
    """
    m, grid = scene.motion, scene.grid
    hh, ww = grid.shape
    n = hh * ww
    cells = np.flatnonzero(grid.free.ravel())
    r, c = np.divmod(cells, ww)
    src, dst, wts = [], [], []
    for k in range(m.n_headings):
        yaw = math.radians(k * m.turn_deg)
        dr, dc = m.step * math.sin(yaw) / grid.cell, m.step * math.cos(yaw) / grid.cell
        # Turns: to the neighbouring headings, same cell.
        for turn in (1, -1):
            src.append(k * n + cells)
            dst.append(((k + turn) % m.n_headings) * n + cells)
            wts.append(np.ones(len(cells)))
        lr, lc = r + round(dr), c + round(dc)
        mr, mc = r + int(round(dr / 2)), c + int(round(dc / 2))
        inside = (lr >= 0) & (lr < hh) & (lc >= 0) & (lc < ww)
        ok = inside.copy()
        ok[inside] = (
            grid.free[lr[inside], lc[inside]]
            & grid.free[np.clip(mr[inside], 0, hh - 1), np.clip(mc[inside], 0, ww - 1)]
        )
        src.append(k * n + cells[ok])
        dst.append(k * n + lr[ok] * ww + lc[ok])
        wts.append(np.full(int(ok.sum()), move_cost))
    s, d, w = np.concatenate(src), np.concatenate(dst), np.concatenate(wts)
    size = m.n_headings * n + 1  # the last node is a virtual source joined to every goal state
    return csr_matrix((w, (d, s)), shape=(size, size))  # reversed: d -> s


class CostToGo:
    """The expert's cost from every lattice state to a successful Done, for one goal category of a scene."""

    def __init__(self, scene: NavScene, category: str, half_fov_deg: float, move_cost: float) -> None:
        self.scene, self.category, self.half_fov_deg, self.move_cost = (
            scene,
            category,
            half_fov_deg,
            move_cost,
        )
        m, grid = scene.motion, scene.grid
        finish = goal_states(scene, category, half_fov_deg)
        graph = lattice_graph(scene, move_cost)
        size = graph.shape[0]
        goals = np.flatnonzero(np.isfinite(finish.ravel()))
        # A virtual source with an edge of each goal state's finishing cost: one Dijkstra run.
        extra = csr_matrix((finish.ravel()[goals], (np.full(len(goals), size - 1), goals)), shape=graph.shape)
        dist = dijkstra(graph + extra, directed=True, indices=size - 1)
        self.values = dist[:-1].reshape(m.n_headings, *grid.shape).astype(np.float32)  # (headings, H, W)

    def value(self, x: float, y: float, heading: int) -> float:
        """Cost-to-go at a continuous position: its cell, or the best neighbour when that cell's centre is blocked."""
        r, c = self.scene.grid.cell_of(x, y)
        v = self.values[heading, r, c]
        if np.isfinite(v):
            return float(v)
        return float(self.values[heading, max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2].min())
