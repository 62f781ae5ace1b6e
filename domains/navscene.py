"""What navigation needs to know about one house, derived once from its spec (pure).

Obstacles, the occupancy grid and its graph, goal instances, occluders for line-of-sight,
and per-category geodesic fields to the success region, computed on first use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix

from domains.geometry import (
    Motion,
    Obstacles,
    OccupancyGrid,
    build_grid,
    field_at,
    geodesic_field,
    grid_graph,
    point_rect_distance,
)
from domains.semantic import class_table
from domains.spec import House, object_aabb

SUCCESS_DISTANCE = 1.0  # metres from the camera to the goal's box, as AI2-THOR's visibilityDistance


@dataclass(frozen=True)
class Instance:
    object_id: int
    category: str
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @property
    def rect(self) -> np.ndarray:
        return np.array([self.lo[0], self.lo[1], self.hi[0], self.hi[1]])

    @property
    def center(self) -> tuple[float, float, float]:
        return tuple((a + b) / 2 for a, b in zip(self.lo, self.hi))  # type: ignore[return-value]  # three floats: mypy cannot count a generator's items

    def horizontal_reach(self, camera_height: float, distance: float = SUCCESS_DISTANCE) -> float:
        """Largest horizontal distance to the footprint at which the camera is within `distance` of the box."""
        dz = max(self.lo[2] - camera_height, 0.0, camera_height - self.hi[2])
        return float(np.sqrt(max(distance**2 - dz**2, 0.0)))

    def camera_distance(self, x: float, y: float, camera_height: float) -> float:
        """3D distance from a camera at (x, y, camera_height) to the closest point of the box."""
        (x0, y0, z0), (x1, y1, z1) = self.lo, self.hi
        dx = max(x0 - x, 0.0, x - x1)
        dy = max(y0 - y, 0.0, y - y1)
        dz = max(z0 - camera_height, 0.0, camera_height - z1)
        return math.sqrt(dx * dx + dy * dy + dz * dz)


@dataclass
class NavScene:
    house: House
    motion: Motion
    camera_height: float
    obstacles: Obstacles  # what the agent's disc may not overlap
    occluders: np.ndarray  # (M, 4) rects of every wall and object
    occluder_tops: np.ndarray  # (M,)
    occluder_ids: np.ndarray  # (M,) object id, -1 for walls
    grid: OccupancyGrid
    graph: csr_matrix
    instances: dict[str, list[Instance]]
    classes: dict[int, int]  # object id -> semantic-frame class (domains.semantic)
    _fields: dict[str, np.ndarray] = field(default_factory=dict)

    def goal_field(self, category: str) -> np.ndarray:
        """Geodesic distance (m) from each cell to the nearest cell where some instance is within reach."""
        if category not in self._fields:
            target = np.zeros(self.grid.shape, bool)
            cx, cy = self.grid.centers()
            for inst in self.instances.get(category, []):
                target |= point_rect_distance(cx, cy, inst.rect) <= inst.horizontal_reach(self.camera_height)
            self._fields[category] = geodesic_field(self.grid, self.graph, target)
        return self._fields[category]

    def distance(self, category: str, x: float, y: float) -> float:
        return field_at(self.grid, self.goal_field(category), x, y)

    def straight_distance(self, category: str, x: float, y: float) -> float:
        """3D distance from the camera at (x, y) to the nearest centre of an instance's box (procthor-rl's l2 shaping distance)."""
        h = self.camera_height
        return min(
            (math.dist((x, y, h), inst.center) for inst in self.instances.get(category, [])), default=math.inf
        )


def build_navscene(house: House, motion: Motion, camera_height: float, cell: float = 0.05) -> NavScene:
    walls = np.array([[w.x0, w.y0, w.x1, w.y1] for w in house.walls], float).reshape(-1, 4)
    boxes = {o.id: object_aabb(o) for o in house.objects}
    blocking = np.array(
        [[*boxes[o.id][0][:2], *boxes[o.id][1][:2]] for o in house.objects if o.blocks], float
    ).reshape(-1, 4)
    obstacles = np.concatenate([walls, blocking])
    occluders = np.concatenate(
        [
            walls,
            np.array([[*boxes[o.id][0][:2], *boxes[o.id][1][:2]] for o in house.objects], float).reshape(
                -1, 4
            ),
        ]
    )
    tops = np.concatenate([[w.height for w in house.walls], [boxes[o.id][1][2] for o in house.objects]])
    ids = np.concatenate([np.full(len(house.walls), -1), [o.id for o in house.objects]]).astype(int)
    x0, y0, x1, y1 = house.bounds
    grid = build_grid((x0 - 0.1, y0 - 0.1, x1 + 0.1, y1 + 0.1), obstacles, motion.radius, cell)
    blocked = Obstacles(obstacles, motion.radius)
    instances: dict[str, list[Instance]] = {}
    for o in house.objects:
        if o.role == "goal":
            instances.setdefault(o.category, []).append(
                Instance(o.id, o.category, boxes[o.id][0], boxes[o.id][1])
            )
    classes = class_table({o.id: o.category for o in house.objects})
    return NavScene(
        house,
        motion,
        camera_height,
        blocked,
        occluders,
        np.asarray(tops, float),
        ids,
        grid,
        grid_graph(grid),
        instances,
        classes,
    )
