"""The DAgger teachers: the next action for one env, as the sampler's workers ask for it during
an imitation warm-up (`ppo.imitation_steps`). `ppo.teacher` picks one:

- expert: the privileged shortest path to the goal, from the first step (it knows the map);
- explorer: searches as an agent that cannot see through walls would, then takes the expert's
  path once the goal has been in view (Habitat-Web, Ramrakhya et al. CVPR 2022: for ObjectNav,
  demonstrations that explore teach better than shortest paths).
"""

from __future__ import annotations

from typing import get_args

import numpy as np

from domains.expert import NoPlan
from domains.geometry import Pose, apply_action, field_at, geodesic_field
from transfer.config import TeacherName

TEACHERS: tuple[str, ...] = get_args(TeacherName)
ROOM_CORE_M = 1.0  # an explorer has visited a room once within this distance of its centre
TURN_COST_M = 0.05  # the explorer's walk: progress (m) a turn must buy


class Teacher:
    """The expert's next action for one env, from a plan made once and followed while it holds.

    Plans come from `env.teacher_plan()`: A* guided by a cost-to-go table built once per house
    and goal (~0.2 s), about 0.6 ms a plan (median; the unguided A* takes 40-60 ms from a start,
    150-230 ms on average). A plan is kept while the env did what it said and remade when the
    episode changed, an action other than the offered one was taken, or a move failed. A
    continued plan and a fresh one from the same state may break ties differently, so a run
    resumed mid-warm-up (its teachers start empty) gets equally short but not always identical labels.
    """

    def __init__(self) -> None:
        self._queue: list[str] = []
        self._offered: tuple[int, int, int] | None = None  # (episode id, steps, invalid) when queue[0] was offered

    def action(self, env) -> int:
        ep = env.episode
        if self._offered is not None and self._queue:
            eid, steps, invalid = self._offered
            if eid == id(ep) and ep.steps == steps + 1 and ep.invalid == invalid and ep.actions[-1] == env.actions.index(self._queue[0]):
                self._queue.pop(0)  # the offered action was taken and moved as planned
            else:
                self._queue = []
        if not self._queue:
            try:
                self._queue = list(env.teacher_plan().actions) or ["Done"]
            except NoPlan:  # no view of the goal is reachable from here: nothing left to find
                self._queue = ["Done"]
        self._offered = (id(ep), ep.steps, ep.invalid)
        return env.actions.index(self._queue[0])


class ExplorerTeacher:
    """Search, then approach. Until an instance of the goal has been in view this episode (any
    distance, `env.goal_in_view()`), walk to the nearest room whose centre it has not reached yet
    (geodesic distance; greedy over the 12 headings of one move), and at each centre turn a full
    circle, the turn cut short the moment the goal shows. Once it has shown, or when every room is
    done, or when the greedy walk is stuck, the expert's plan (`Teacher`) to the goal.

    Everything it acts on but the room layout is what the agent itself could know: what it has
    seen and where it has been. The rooms' fields are cached per house and room.
    """

    def __init__(self) -> None:
        self._expert = Teacher()
        self._episode: int | None = None
        self._done_rooms: set[int] = set()
        self._spin = 0  # RotateLeft actions left in the current room's full turn
        self._approach = False  # the goal has been seen (or nothing is left to search): the expert leads
        self._fields: dict[tuple[int, int], np.ndarray] = {}

    def _field(self, env, room) -> np.ndarray:
        key = (env.episode.house_index, room.id)
        if key not in self._fields:
            scene = env.scene
            cx, cy = scene.grid.centers()
            mx, my = (room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2
            core = (np.hypot(cx - mx, cy - my) <= ROOM_CORE_M) & scene.grid.free
            if not core.any():  # the centre is furnished over: any free cell of the room
                core = (cx > room.x0) & (cx < room.x1) & (cy > room.y0) & (cy < room.y1)
            if len(self._fields) >= 64:
                self._fields.clear()
            self._fields[key] = geodesic_field(scene.grid, scene.graph, core)
        return self._fields[key]

    def action(self, env) -> int:
        ep = env.episode
        if self._episode != id(ep):
            self._episode, self._done_rooms, self._spin, self._approach = id(ep), set(), 0, False
        self._approach = self._approach or env.goal_in_view()
        if self._approach:
            return self._expert.action(env)
        grid, pose = env.scene.grid, ep.pose
        rooms = {room.id: (room, field_at(grid, self._field(env, room), pose.x, pose.y)) for room in env.scene.house.rooms}
        for rid, (_, d) in rooms.items():
            if d == 0.0 and rid not in self._done_rooms:  # at a new room's centre: look all round it
                self._done_rooms.add(rid)
                self._spin = env.domain.motion.n_headings - 1
        if self._spin > 0:
            self._spin -= 1
            return env.actions.index("RotateLeft")
        todo = [(d, rid) for rid, (_, d) in rooms.items() if rid not in self._done_rooms and np.isfinite(d)]
        if not todo:
            self._approach = True  # nothing left to search: go to the goal
            return self._expert.action(env)
        here, target = min(todo)
        field = self._field(env, rooms[target][0])
        motion, n = env.domain.motion, env.domain.motion.n_headings
        best, best_h = np.inf, None
        for turn in range(n):
            h = (pose.heading + turn) % n
            q, ok = apply_action(Pose(pose.x, pose.y, h, pose.horizon), "MoveAhead", motion, env.scene.obstacles)
            if ok and (v := field_at(grid, field, q.x, q.y)) < here - 1e-9:
                # Each turn costs TURN_COST_M of progress: otherwise a path between two headings
                # zigzags, a turn before every move.
                score = v + TURN_COST_M * min(turn, n - turn)
                if score < best:
                    best, best_h = score, h
        if best_h is None:  # no move gets closer (a corner the snapped field cannot see): the expert
            self._approach = True
            return self._expert.action(env)
        turn = (best_h - pose.heading) % n
        if turn == 0:
            return env.actions.index("MoveAhead")
        return env.actions.index("RotateLeft" if turn <= n // 2 else "RotateRight")


_CLASSES: dict[str, type[Teacher | ExplorerTeacher]] = {"expert": Teacher, "explorer": ExplorerTeacher}


def make_teacher(name: str) -> Teacher | ExplorerTeacher:
    """The teacher `ppo.teacher` names."""
    if name not in _CLASSES:
        raise ValueError(f"unknown teacher {name!r}; allowed: {', '.join(TEACHERS)}")
    return _CLASSES[name]()
