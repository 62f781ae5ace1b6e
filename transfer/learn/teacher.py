"""The teachers: the next action for one env, as the sampler's workers ask for it during an
imitation warm-up (`ppo.imitation_steps`) and, with kickstarting (`ppo.kickstart_coef`), on every
state of PPO's rollouts. `ppo.teacher` picks one:

- expert: the privileged shortest path to the goal, from the first step (it knows the map);
- explorer: searches as an agent that cannot see through walls would, then takes the expert's
  path once the goal has been in view (Habitat-Web, Ramrakhya et al. CVPR 2022: for ObjectNav,
  demonstrations that explore teach better than shortest paths). It reads the house's room
  layout to pick where to search next;
- frontier: searches by frontiers of what it has seen itself, then takes the expert's path once
  the goal has been in view; before that it acts only on its own pose and what it has seen.
"""

from __future__ import annotations

from typing import Any, get_args

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix

from domains.expert import NoPlan
from domains.frontier import frontiers, opaque_mask, visible_cells
from domains.geometry import OccupancyGrid, Pose, apply_action, field_at, geodesic_field, grid_graph
from transfer.config import TeacherName

TEACHERS: tuple[str, ...] = get_args(TeacherName)
ROOM_CORE_M = 1.0  # an explorer has visited a room once within this distance of its centre
TURN_COST_M = 0.05  # the explorer's walk: progress (m) a turn must buy
FRONTIER_REACHED_M = 0.3  # within this of a frontier that still shows, the frontier teacher gives it up
FRONTIER_PATIENCE = 80  # steps on the way to one frontier before it is given up (a loop it cannot leave)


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
        # (episode, steps, invalid) when queue[0] was offered. Every teacher here holds the episode
        # object, never its id(): a new episode's object could be given a freed one's id.
        self._offered: tuple[Any, int, int] | None = None
        # The episode in which a search found no view of the goal. It is not searched again: a
        # failed search is two A* runs of up to 300k expansions (guided, then not), and an agent
        # that wanders on in a part of the house from which no plan is found made the teacher
        # replan on every step, since each step departs from the offered Done: minutes of a
        # sampler's time in one such episode.
        self._hopeless: object | None = None

    def gave_up(self, env) -> bool:
        """Whether a search in this episode found no plan (the teacher labels Done from then on)."""
        return self._hopeless is env.episode

    def action(self, env) -> int:
        ep = env.episode
        if self.gave_up(env):
            return env.actions.index("Done")
        if self._offered is not None and self._queue:
            offered_ep, steps, invalid = self._offered
            if (
                offered_ep is ep
                and ep.steps == steps + 1
                and ep.invalid == invalid
                and ep.actions[-1] == env.actions.index(self._queue[0])
            ):
                self._queue.pop(0)  # the offered action was taken and moved as planned
            else:
                self._queue = []
        if not self._queue:
            try:
                self._queue = list(env.teacher_plan().actions) or ["Done"]
            except NoPlan:  # no view of the goal is reachable from here: nothing left to find
                self._queue, self._hopeless = ["Done"], ep
        self._offered = (ep, ep.steps, ep.invalid)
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
        self._episode: object | None = None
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

    def gave_up(self, env) -> bool:
        return self._expert.gave_up(env)

    def action(self, env) -> int:
        ep = env.episode
        if self._episode is not ep:
            self._episode, self._done_rooms, self._spin, self._approach = ep, set(), 0, False
        self._approach = self._approach or env.goal_in_view()
        if self._approach:
            return self._expert.action(env)
        grid, pose = env.scene.grid, ep.pose
        rooms = {
            room.id: (room, field_at(grid, self._field(env, room), pose.x, pose.y))
            for room in env.scene.house.rooms
        }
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
        action = _descend(env, self._field(env, rooms[target][0]), here)
        if action is None:  # no move gets closer (a corner the snapped field cannot see): the expert
            self._approach = True
            return self._expert.action(env)
        return action


class FrontierTeacher:
    """Search by frontiers (Yamauchi 1997), then approach. It keeps a map of the cells its camera
    has seen (`domains.frontier`: rays within the field of view, stopped by walls and anything
    as tall as the eye) and walks to the nearest frontier, a seen free cell next to unseen ones,
    by a path through cells it has seen. It looks all round once at the start. Once an instance
    of the goal has been in view, or when no frontier is left, the expert's plan (`Teacher`).

    Unlike `ExplorerTeacher` it never reads the house's room layout: where it goes next depends
    only on what it has seen from where it has been, which is what the student's own memory can
    hold. A frontier it reached without clearing it, or could not get closer to, is given up.
    """

    def __init__(self) -> None:
        self._expert = Teacher()
        self._episode: object | None = None
        self._opaque: tuple[int, np.ndarray] | None = None  # (house index, mask), per house
        self._seen = np.zeros((0, 0), bool)
        self._given_up = np.zeros((0, 0), bool)
        self._target: np.ndarray | None = None  # the frontier being walked to, as a mask
        self._field = np.zeros((0, 0))
        self._target_steps = 0
        self._spin = 0
        self._approach = False

    @property
    def seen(self) -> np.ndarray:
        """The cells seen so far this episode (read-only use: pictures, tests)."""
        return self._seen

    @property
    def searching(self) -> bool:
        """Still searching: the goal has not shown and frontiers are left (the expert does not lead yet)."""
        return not self._approach

    @property
    def given_up(self) -> np.ndarray:
        """The frontier cells given up this episode: never walked to again."""
        return self._given_up

    @property
    def opaque(self) -> np.ndarray:
        """The current house's cells that stop a ray."""
        assert self._opaque is not None, "no episode yet"
        return self._opaque[1]

    def _start(self, env) -> None:
        scene, ep = env.scene, env.episode
        if self._opaque is None or self._opaque[0] != ep.house_index:
            self._opaque = (
                ep.house_index,
                opaque_mask(scene.grid, scene.occluders, scene.occluder_tops, scene.camera_height),
            )
        self._episode = ep
        self._seen = np.zeros(scene.grid.shape, bool)
        self._given_up = np.zeros(scene.grid.shape, bool)
        self._target, self._target_steps, self._approach = None, 0, False
        self._spin = env.domain.motion.n_headings - 1

    def gave_up(self, env) -> bool:
        return self._expert.gave_up(env)

    def action(self, env) -> int:
        if self._episode is not env.episode:
            self._start(env)
        self._approach = self._approach or env.goal_in_view()
        if self._approach:
            return self._expert.action(env)
        scene, pose = env.scene, env.episode.pose
        assert self._opaque is not None
        opaque = self._opaque[1]
        # Frames are square: the horizontal field of view is the vertical one.
        self._seen |= visible_cells(
            scene.grid, opaque, pose.x, pose.y, pose.heading * env.domain.motion.turn_deg, env.half_fov_deg()
        )
        if self._spin > 0:
            self._spin -= 1
            return env.actions.index("RotateLeft")
        for _ in range(3):  # a given-up frontier makes room for the next one
            # Given-up cells can never be frontiers again (they are seen: marking them seen would not drop them).
            labels = frontiers(self._seen, scene.grid.free & ~self._given_up)
            if self._target is not None:
                here = field_at(scene.grid, self._field, pose.x, pose.y)
                cleared = not (self._target & (labels > 0)).any()
                if not cleared and (here <= FRONTIER_REACHED_M or self._target_steps >= FRONTIER_PATIENCE):
                    self._given_up |= self._target  # at it, or long on the way, and still not seen past it
                    labels = frontiers(self._seen, scene.grid.free & ~self._given_up)
                    cleared = True
                if cleared:
                    self._target = None
            if self._target is None:
                near = self._near(scene, pose)
                known = OccupancyGrid(
                    scene.grid.origin, scene.grid.cell, scene.grid.free & (self._seen | near)
                )
                graph = grid_graph(known)
                self._target = self._nearest(known, graph, near, labels)
                if self._target is None:
                    break  # nothing left to search
                self._field = geodesic_field(known, graph, self._target)
                self._target_steps = 0
            action = _descend(env, self._field, field_at(scene.grid, self._field, pose.x, pose.y))
            if action is not None:
                self._target_steps += 1
                return action
            self._given_up |= self._target
            self._target = None
        self._approach = True
        return self._expert.action(env)

    @staticmethod
    def _near(scene, pose: Pose) -> np.ndarray:
        """The 5 x 5 cells round the agent's own: known free, seen or not (it stands there). Two
        cells each way, because the agent's disc can fit where its cell's centre is not free
        (`field_at`'s neighbour rule), and the path search needs a free cell to start from."""
        out = np.zeros(scene.grid.shape, bool)
        r, c = scene.grid.cell_of(pose.x, pose.y)
        out[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3] = True
        return out

    @staticmethod
    def _nearest(
        known: OccupancyGrid, graph: csr_matrix, here: np.ndarray, labels: np.ndarray
    ) -> np.ndarray | None:
        """Mask of the frontier nearest to the cells `here` by a path through `known` (the seen
        free cells); None when none is reachable."""
        if labels.max() == 0:
            return None
        dist = geodesic_field(known, graph, here)
        best = ndimage.minimum(dist, labels, index=np.arange(1, labels.max() + 1))
        if not np.isfinite(np.min(best)):
            return None
        return labels == int(np.argmin(best)) + 1


def _descend(env, field: np.ndarray, here: float) -> int | None:
    """The action that starts the best one-move descent of `field` from the agent's pose: greedy
    over the headings, each turn costing TURN_COST_M of progress; None when no move gets closer."""
    pose, grid = env.episode.pose, env.scene.grid
    motion = env.domain.motion
    n = motion.n_headings
    best, best_h = np.inf, None
    for turn in range(n):
        h = (pose.heading + turn) % n
        q, ok = apply_action(Pose(pose.x, pose.y, h, pose.horizon), "MoveAhead", motion, env.scene.obstacles)
        if ok and (v := field_at(grid, field, q.x, q.y)) < here - 1e-9:
            # Without a cost per turn a path between two headings zigzags, a turn before every move.
            score = v + TURN_COST_M * min(turn, n - turn)
            if score < best:
                best, best_h = score, h
    if best_h is None:
        return None
    turn = (best_h - pose.heading) % n
    if turn == 0:
        return env.actions.index("MoveAhead")
    return env.actions.index("RotateLeft" if turn <= n // 2 else "RotateRight")


AnyTeacher = Teacher | ExplorerTeacher | FrontierTeacher
_CLASSES: dict[str, type[AnyTeacher]] = {
    "expert": Teacher,
    "explorer": ExplorerTeacher,
    "frontier": FrontierTeacher,
}


def make_teacher(name: str) -> AnyTeacher:
    """The teacher `ppo.teacher` names."""
    if name not in _CLASSES:
        raise ValueError(f"unknown teacher {name!r}; allowed: {', '.join(TEACHERS)}")
    return _CLASSES[name]()
