"""The privileged expert: shortest action sequences to a state from which Done succeeds.

It searches the agent's own motion lattice (0.25 m moves on 30-degree headings, the very
`apply_action` the env steps with) by A*, with the occupancy-grid geodesic as heuristic.
The same search with rotations free gives the shortest travelable path, SPL's l_i; with
every action costing one it gives the fewest actions, SEL's w_i, and the expert's plan.

A goal state is geometric: the camera within the success distance of an instance's box, its
centre inside the view with a margin, and a line of sight clear of every other wall and object
box. The env's own success test renders the segmentation; the margins keep the two in step.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from domains.geometry import Pose, apply_action, field_at, line_of_sight
from domains.navscene import SUCCESS_DISTANCE, Instance, NavScene

DISTANCE_MARGIN = 0.05
VIEW_MARGIN_DEG = 6.0
KEY_RESOLUTION = 0.04  # metres: lattice states closer than this are one state in the search
MOVES = ("MoveAhead", "RotateLeft", "RotateRight")


@dataclass(frozen=True)
class Plan:
    actions: tuple[str, ...]  # ends with "Done"
    moves: int

    @property
    def length(self) -> int:
        return len(self.actions)


class NoPlan(RuntimeError):
    """No goal state is reachable in the motion lattice from this start.

    `explored`: when the search ran out of states (not out of budget), the keys of every state it
    reached (`state_key`); none of them reaches a goal state either, since each move can be undone (a
    turn round and a move back), so the states reachable from any of them are these same states."""

    def __init__(self, message: str, explored: frozenset[tuple[int, int, int]] | None = None) -> None:
        super().__init__(message)
        self.explored = explored


def state_key(p: Pose, moves_only: bool) -> tuple[int, int, int]:
    """A search state's key: poses closer than KEY_RESOLUTION are one state (and, for "moves", any heading)."""
    return round(p.x / KEY_RESOLUTION), round(p.y / KEY_RESOLUTION), (0 if moves_only else p.heading)


def in_view(
    pose: Pose,
    horizon: int,
    turn_deg: int,
    eye_z: float,
    target: tuple[float, float, float],
    half_fov_deg: float,
) -> bool:
    """Whether `target` projects inside the (square) image, `VIEW_MARGIN_DEG` from its edges."""
    yaw, pitch = math.radians(pose.heading * turn_deg), math.radians(horizon)
    vx, vy, vz = target[0] - pose.x, target[1] - pose.y, target[2] - eye_z
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    depth = vx * cy * cp + vy * sy * cp - vz * sp  # along the optical axis
    if depth <= 0.05:
        return False
    right = vx * sy - vy * cy
    up = vx * cy * sp + vy * sy * sp + vz * cp
    lim = math.tan(math.radians(half_fov_deg - VIEW_MARGIN_DEG)) * depth
    return abs(right) <= lim and abs(up) <= lim


def view_horizon(
    scene: NavScene, pose: Pose, inst: Instance, half_fov_deg: float, turn_deg: int
) -> int | None:
    """The horizon nearest the current one from which `inst` is seen from `pose`, if any."""
    h = scene.camera_height
    if inst.camera_distance(pose.x, pose.y, h) > SUCCESS_DISTANCE - DISTANCE_MARGIN:
        return None
    eye = (pose.x, pose.y, h)
    m = scene.motion
    horizons = sorted(
        range(m.min_horizon, m.max_horizon + 1, m.look_deg), key=lambda z: abs(z - pose.horizon)
    )
    for z in horizons:
        if in_view(pose, z, turn_deg, h, inst.center, half_fov_deg):
            keep = scene.occluder_ids != inst.object_id
            if line_of_sight(eye, inst.center, scene.occluders[keep], scene.occluder_tops[keep]):
                return z
            return None  # line of sight does not depend on the horizon
    return None


def goal_horizon(scene: NavScene, pose: Pose, category: str, half_fov_deg: float) -> int | None:
    """Best horizon to end at (fewest looks), over every instance of the category."""
    best = None
    for inst in scene.instances.get(category, []):
        z = view_horizon(scene, pose, inst, half_fov_deg, scene.motion.turn_deg)
        if z is not None and (best is None or abs(z - pose.horizon) < abs(best - pose.horizon)):
            best = z
    return best


def _look_actions(start: int, end: int, look_deg: int) -> list[str]:
    n = abs(end - start) // look_deg
    return ["LookDown" if end > start else "LookUp"] * n


def plan(
    scene: NavScene,
    start: Pose,
    category: str,
    half_fov_deg: float,
    objective: Literal["actions", "moves"] = "actions",
    max_expansions: int = 300_000,
    move_cost: float = 1.0,
    guide: Callable[[Pose], float] | None = None,
) -> Plan:
    """A* over the motion lattice; `objective` says what one step costs (see module docstring).

    "actions": states are (position, heading), every action costs 1, Done and looks included.
    "moves": rotations are free, so a state is a position and its successors are one move along
    each of the 12 headings; only the number of moves is returned.
    `guide` replaces the heuristic (the imitation teacher passes a cost-to-go table's lookup:
    nearly exact, so the search expands little more than the path; no longer admissible by the
    table's snapping, so a plan may be a step or two longer than the optimum).
    """
    m = scene.motion
    field = scene.goal_field(category)
    moves_only = objective == "moves"
    counter = itertools.count()
    headings = range(m.n_headings)

    def heuristic(p: Pose) -> float:
        if guide is not None and math.isfinite(v := guide(p)):
            return v
        # (where the guide has no value, e.g. an off-centre pose its snapped lattice cannot reach, the field's: never prune)
        # grid paths overestimate by <= 8%
        return move_cost * field_at(scene.grid, field, p.x, p.y) / m.step / 1.09

    def key(p: Pose) -> tuple[int, int, int]:
        return state_key(p, moves_only)

    def successors(p: Pose) -> list[tuple[str, Pose, int]]:
        if moves_only:
            ahead = [
                apply_action(Pose(p.x, p.y, h, p.horizon), "MoveAhead", m, scene.obstacles) for h in headings
            ]
            return [("MoveAhead", q, 1) for q, ok in ahead if ok]
        out: list[tuple[str, Pose, int]] = []
        for action in MOVES:
            q, ok = apply_action(p, action, m, scene.obstacles)
            if ok:
                out.append((action, q, move_cost if action == "MoveAhead" else 1))  # type: ignore[arg-type]  # a float cost for MoveAhead: A* sums floats
        return out

    def goal(p: Pose) -> int | None:
        if not moves_only:
            return goal_horizon(scene, p, category, half_fov_deg)
        for h in headings:
            if (z := goal_horizon(scene, Pose(p.x, p.y, h, p.horizon), category, half_fov_deg)) is not None:
                return z
        return None

    k0 = key(start)
    parents: dict[tuple[int, int, int], tuple[tuple[int, int, int] | None, str | None, Pose]] = {
        k0: (None, None, start)
    }
    best_g = {k0: 0}
    # Ties on f go to the deeper entry (larger g), which keeps A* off the plateaus of equal f.
    heap: list = [(heuristic(start), 0, next(counter), k0, None)]
    expansions = 0
    while heap and expansions <= max_expansions:
        _, neg_g, _, k, final = heapq.heappop(heap)
        if final is not None:  # a terminal entry: the cheapest goal reached
            return _reconstruct(parents, k, final, start.horizon, m.look_deg)
        g = -neg_g
        if g > best_g.get(k, np.inf):
            continue
        pose = parents[k][2]
        expansions += 1
        if (z := goal(pose)) is not None:
            done = 0 if moves_only else abs(z - pose.horizon) // m.look_deg + 1
            heapq.heappush(heap, (g + done, -(g + done), next(counter), k, z))
        for action, nxt, cost in successors(pose):
            ng, nk = g + cost, key(nxt)
            if ng < best_g.get(nk, np.inf):
                h = heuristic(nxt)
                if np.isfinite(h):
                    best_g[nk] = ng
                    parents[nk] = (k, action, nxt)
                    heapq.heappush(heap, (ng + h, -ng, next(counter), nk, None))
    raise NoPlan(
        f"no view of a {category} reachable from ({start.x:.2f}, {start.y:.2f}) within {max_expansions} expansions",
        frozenset(best_g) if not heap else None,
    )


def _reconstruct(
    parents: dict, k: tuple[int, int, int], horizon: int, start_horizon: int, look_deg: int
) -> Plan:
    actions: list[str] = []
    while parents[k][0] is not None:
        prev, action, _ = parents[k]
        actions.append(action)
        k = prev
    actions.reverse()
    moves = sum(a == "MoveAhead" for a in actions)
    return Plan(tuple(actions + _look_actions(start_horizon, horizon, look_deg) + ["Done"]), moves)
