"""The ObjectNav task as one gymnasium env over any NavSim.

Spaces, actions, reward, success and episode sampling live here, so every domain shares them
by construction; a domain brings only a house generator, its splits and a simulator.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from domains import expert
from domains.cost_to_go import CostToGo
from domains.expert import NoPlan, Plan, plan
from domains.geometry import Motion, Pose, apply_action, field_at
from domains.navscene import SUCCESS_DISTANCE, Instance, NavScene, build_navscene
from domains.reward import OBSERVATIONS, SEMANTIC_DOMAINS, SHAPINGS, Observation, Reward, Shaping  # noqa: F401 - re-exported: the env's public names
from domains.semantic import semantic_frame
from domains.sim import Camera, NavSim
from domains.spec import GOAL_CATEGORIES, House

# ProcTHOR's action order (procthor-rl ObjectNav), carried by name so adaptation can map them.
ACTIONS: tuple[str, ...] = ("MoveAhead", "RotateLeft", "RotateRight", "Done", "LookUp", "LookDown")


EXPERT_MOVE_COST = 1.2
TABLES_CACHED = 6  # cost-to-go tables an env keeps (a house's goals; ~1 MB each)
# SPL's and SEL's references from an episode's start cost two exact A* searches, 1-2 s an
# episode (92% of a random agent's val evaluation, measured with cProfile at 16 px). Every
# evaluation of a manifest meets the same seeded episodes again (a sweep's trials, a run's val
# checkpoints, one agent after another), so they are kept per process, keyed by what fixes them.
REFERENCES_CACHED = 4096
_REFERENCES: OrderedDict[tuple, tuple[float, int]] = OrderedDict()


def forget_references() -> None:
    """Empty the process's reference cache (benchmarks measure a cold evaluation with it)."""
    _REFERENCES.clear()


def _recall(key: tuple | None) -> tuple[float, int] | None:
    """The cached references for `key`, freshened as the most recently used; None if absent (or no key)."""
    if key is None or key not in _REFERENCES:
        return None
    _REFERENCES.move_to_end(key)
    return _REFERENCES[key]


def _remember(key: tuple | None, reference: tuple[float, int]) -> None:
    if key is not None:
        _REFERENCES[key] = reference
        while len(_REFERENCES) > REFERENCES_CACHED:
            _REFERENCES.popitem(last=False)


class EpisodeError(ValueError):
    """No valid episode can be drawn (no goal present, or none reachable)."""


@dataclass(frozen=True)
class DomainSpec:
    """Everything that makes a domain a domain; the env reads nothing else."""

    name: str
    splits: dict[str, tuple[int, int]]
    generate: Callable[[int, str], House]
    make_sim: Callable[[Camera], NavSim]
    camera: Camera = Camera()
    motion: Motion = Motion()
    goal_categories: tuple[str, ...] = GOAL_CATEGORIES
    max_steps: int = 500
    # Episodes start looking 30 degrees down, as the paper's code starts them (procthor-rl's
    # ProcTHORObjectNavTaskSampler.next_task teleports to horizon=30): from the 0.87 m camera the
    # floor then shows from 0.47 m ahead, where a level camera sees none nearer than 1.41 m.
    start_horizon: int = 30
    reward: Reward = Reward()
    min_visible_pixels: int = 1
    houses_cached: int = 8

    def __post_init__(self) -> None:
        m = self.motion
        if not m.min_horizon <= self.start_horizon <= m.max_horizon or self.start_horizon % m.look_deg:
            raise ValueError(
                f"start_horizon {self.start_horizon} is not on the look lattice; allowed: multiples of {m.look_deg} from {m.min_horizon} to {m.max_horizon}"
            )

    def house_seed(self, split: str, index: int) -> int:
        """The generator seed of the `index`-th house of a split (splits are disjoint seed ranges)."""
        return self.splits[split][0] + index


@dataclass
class EpisodeState:
    house_index: int
    goal: str
    pose: Pose
    start: Pose
    steps: int = 0
    invalid: int = 0
    path_length: float = 0.0
    distance: float = 0.0
    # The shaping's own distance (geodesic, or straight-line to a goal's centre) now and its least so far.
    measure: float = 0.0
    closest: float | None = None  # starts at `measure`
    # coverage-bonus cell -> steps ended in it
    visits: dict[tuple[int, int], int] = field(default_factory=dict)
    positions: list[tuple[float, float]] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    success: bool = False
    _reference: tuple[float, int] | None = None

    def __post_init__(self) -> None:
        if self.closest is None:
            self.closest = self.measure


@dataclass(frozen=True)
class EpisodeOptions:
    """How an env draws and ends its episodes. The defaults are an evaluation's; training may reuse
    houses, follow a curriculum of start distances, re-draw materials and let a failed Done go on."""

    episodes_per_house: int = 1
    # A training curriculum's cap on the start's geodesic distance to the goal (None: any).
    max_start_distance: float | None = None
    min_start_distance: float = 0.5  # a start closer than this would be no task
    min_steps_per_house: int = 0  # a training sampler's auto-resets stay in a house at least this long
    # False: a Done that fails costs domain.reward.failed_stop and the episode goes on (a
    # training-only lever, after rmrl's not-terminate-if-incorrect-done); evaluation keeps True.
    failed_done_ends: bool = True
    # the share of episodes that re-draw every object's look (training split only)
    material_randomization: float = 0.0


class ObjectNavEnv(gym.Env):
    """Find an instance of the goal category and call Done within 1.0 m of it, while it is seen."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        domain: DomainSpec,
        split: str = "train",
        house: int | None = None,
        render_mode: str | None = None,
        house_spec: House | None = None,
        observation: str = "rgb",  # checked below against OBSERVATIONS: it comes from users and configs
        episodes: EpisodeOptions = EpisodeOptions(),
    ) -> None:
        if observation not in OBSERVATIONS:
            raise ValueError(f"unknown observation {observation!r}; allowed: {', '.join(OBSERVATIONS)}")
        self.domain = domain
        # "semantic": the frame slot carries the simulator's category segmentation and depth
        # (domains.semantic), a privileged diagnostic for the semantic_oracle backbone.
        self.observation = observation
        self.failed_done_ends = episodes.failed_done_ends
        # Training split only: an evaluation always sees each house's own look.
        self.material_randomization = episodes.material_randomization if split == "train" else 0.0
        # its own stream: drawing materials never moves the episodes' draws
        self._material_rng = np.random.default_rng(0)
        self._materials_drawn = False
        # a training sampler sets it to label each state with would_succeed() (ppo.stop_aux_coef)
        self.label_stops = False
        self.label_views = False  # ... and this to label each with goal_in_view() (ppo.goal_aux_coef)
        # (scene, pose, visible pixels): `_any_visible`'s last render
        self._visible_at: tuple[object, Pose, dict[int, int]] | None = None
        # the current frame's object id per pixel (None where the sim gives none)
        self._frame_ids: np.ndarray | None = None
        self.split = split
        # A given spec (e.g. a user's house JSON) replaces the generator: it is house 0.
        self.house_spec = house_spec
        self.fixed_house = 0 if house_spec is not None else house
        # Attributes, not the frozen options: a sampler's `configure` moves a curriculum's distances.
        self.episodes_per_house = episodes.episodes_per_house
        self.min_steps_per_house = episodes.min_steps_per_house
        self.max_start_distance = episodes.max_start_distance
        self.min_start_distance = episodes.min_start_distance
        self._house_episodes = 0
        self._house_steps = 0  # steps taken in the current house (a training sampler's auto-resets)
        self.render_mode = render_mode
        self.actions = ACTIONS
        lo, hi = domain.splits[split]
        self.n_houses = hi - lo
        res = domain.camera.resolution
        self.observation_space = gym.spaces.Dict(
            {
                "rgb": gym.spaces.Box(0, 255, (res, res, 3), np.uint8),
                "goal": gym.spaces.Discrete(len(domain.goal_categories)),
            }
        )
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self.sim: NavSim = domain.make_sim(domain.camera)
        if self.material_randomization and not hasattr(self.sim, "randomize_materials"):
            self.sim.close()
            raise ValueError(
                f"domain {domain.name} cannot re-draw materials; allowed: material_randomization 0 there (pybullet-houses can)"
            )
        if observation == "semantic" and not hasattr(self.sim, "semantic"):
            self.sim.close()
            raise ValueError(
                f"domain {domain.name} renders no semantic frames; allowed with observation semantic: {', '.join(SEMANTIC_DOMAINS)}"
            )
        self._scenes: OrderedDict[int, NavScene] = OrderedDict()
        self._reachable: dict[
            tuple[int, str, float, float], bool
        ] = {}  # (scene, goal, start) -> a view of the goal is reachable
        # (scene, goal) -> the search states a failed search ran through, within one draw of an episode:
        # no view is reachable from any of them (expert.NoPlan.explored), so a later start of the same
        # draw among them fails without a search of its own. A house whose goal no start can see then
        # fails in one search, not one a redraw. Cleared at each draw: a state stands for every pose
        # within KEY_RESOLUTION of it, so a start's verdict could depend on what an earlier draw
        # searched; within one draw the attempts follow the seed, so episode i stays everyone's.
        self._no_view: dict[tuple[int, str], set[tuple[int, int, int]]] = {}
        self._tables: dict[
            tuple[int, str], CostToGo
        ] = {}  # the teacher's cost-to-go tables, by (house, goal)
        self._loaded: int | None = None
        self._scene: NavScene | None = None
        self._episode: EpisodeState | None = None
        self._frame: np.ndarray | None = None

    @property
    def episode(self) -> EpisodeState:
        """The current episode; a RuntimeError before the first reset()."""
        if self._episode is None:
            raise RuntimeError("call reset() first")
        return self._episode

    @property
    def scene(self) -> NavScene:
        """The current house's geometry; a RuntimeError before the first reset()."""
        if self._scene is None:
            raise RuntimeError("call reset() first")
        return self._scene

    # -- houses ---------------------------------------------------------------------------

    def house_seed(self, index: int) -> int:
        if self.house_spec is not None:
            return self.house_spec.seed
        return self.domain.house_seed(self.split, index)

    def _navscene(self, index: int) -> NavScene:
        """The house's derived geometry, cached; the simulator is not touched (sampling stays cheap)."""
        if index not in self._scenes:
            house = self.house_spec or self.domain.generate(self.house_seed(index), self.split)
            self._scenes[index] = build_navscene(house, self.domain.motion, self.domain.camera.height)
            while len(self._scenes) > self.domain.houses_cached:
                self._scenes.popitem(last=False)
        self._scenes.move_to_end(index)
        return self._scenes[index]

    def _draw_materials(self, seed: int | None) -> None:
        """With probability material_randomization, this episode's objects get new colours and textures; else their own."""
        if not self.material_randomization:
            return
        if seed is not None:
            self._material_rng = np.random.default_rng([seed, 7919])
        if self._material_rng.random() < self.material_randomization:
            self.sim.randomize_materials(self._material_rng)  # type: ignore[attr-defined]  # checked at construction
            self._materials_drawn = True
        elif self._materials_drawn:
            self.sim.randomize_materials(None)  # type: ignore[attr-defined]
            self._materials_drawn = False

    def _load(self, index: int) -> None:
        if self._loaded != index:
            self.sim.load(self._scenes[index].house)
            self._materials_drawn = False  # a fresh build has the house's own materials
            self._loaded = index
            self._visible_at = None  # a render of the house that was loaded before

    # -- episodes ---------------------------------------------------------------------------

    def preview(self, seed: int) -> EpisodeState:
        """The episode `reset(seed=seed)` would draw, without loading or rendering anything."""
        return self.sample_episode(seeding.np_random(seed)[0])

    def sample_episode(
        self, rng: np.random.Generator, house: int | None = None, feasible: bool = True
    ) -> EpisodeState:
        """House, goal and start pose: the goal is present, not yet in reach, and reachable on the grid.

        With `feasible` (every seeded episode: the manifests that evaluations score), a view of the
        goal must also be reachable by the agent's own motion, as the expert's planner finds it: the
        grid's distance field alone let about 1% of episodes through with no such view. A start that
        fails is drawn again from the same generator, so episode i stays the same for everyone, and
        unchanged wherever it was feasible. A training sampler's unseeded resets skip the check: it
        costs about 0.2 s a start here, and an untrained agent ends an episode every few steps."""
        self._no_view.clear()
        for attempt in range(100):
            index = (
                self.fixed_house
                if self.fixed_house is not None
                else house
                if house is not None and attempt == 0
                else int(rng.integers(self.n_houses))
            )
            scene = self._navscene(index)
            goals = [c for c in self.domain.goal_categories if c in scene.instances]
            if not goals:
                continue
            goal = goals[int(rng.integers(len(goals)))]
            field = scene.goal_field(goal)
            near = field <= self.max_start_distance if self.max_start_distance is not None else True
            starts = np.flatnonzero(
                scene.grid.free & np.isfinite(field) & (field > self.min_start_distance) & near
            )
            if len(starts) == 0:
                continue
            r, c = np.unravel_index(int(starts[int(rng.integers(len(starts)))]), scene.grid.shape)
            cx, cy = scene.grid.centers()
            pose = Pose(
                float(cx[r, c]),
                float(cy[r, c]),
                int(rng.integers(self.domain.motion.n_headings)),
                self.domain.start_horizon,
            )
            if feasible and not self._view_reachable(index, scene, goal, pose):
                continue
            distance = scene.distance(goal, pose.x, pose.y)
            measure = (
                scene.straight_distance(goal, pose.x, pose.y)
                if self.domain.reward.straight_line
                else distance
            )
            return EpisodeState(
                index, goal, pose, pose, distance=distance, measure=measure, positions=[(pose.x, pose.y)]
            )
        where = (
            "the house"
            if self.house_spec is not None
            else f"house {self.fixed_house}"
            if self.fixed_house is not None
            else f"split {self.split!r}"
        )
        raise EpisodeError(
            f"{where} has no goal of {', '.join(self.domain.goal_categories)} reachable from a free start"
        )

    def _view_reachable(self, index: int, scene: NavScene, goal: str, pose: Pose) -> bool:
        """Can the agent's moves reach a pose that sees the goal? The expert's planner with rotations
        free (positions only: a dozen times fewer states than the expert's own search), cached per start."""
        key = (index, goal, round(pose.x, 4), round(pose.y, 4))  # a house index always builds the same house
        dead = self._no_view.get((index, goal))
        if key not in self._reachable and dead is not None and expert.state_key(pose, True) in dead:
            return False  # not cached per start: this draw's verdict, not the start's own search
        if key not in self._reachable:
            field, step = scene.goal_field(goal), self.domain.motion.step
            # Any path will do, not the shortest: a heuristic weighted 5x makes the search greedy
            # (tens of expansions where a reachable view exists); without one it still visits every
            # reachable position before it gives up, so the answer is exact either way.
            greedy = lambda p: 5.0 * field_at(scene.grid, field, p.x, p.y) / step
            try:
                # The planner by its module, not this module's `plan`: a feasibility search is not a
                # reference search (tests count those to check that references are shared).
                expert.plan(scene, pose, goal, self.half_fov_deg(), "moves", guide=greedy)
                self._reachable[key] = True
            except NoPlan as e:
                self._reachable[key] = False
                if e.explored is not None:
                    self._no_view.setdefault((index, goal), set()).update(e.explored)
            while len(self._reachable) > 20_000:
                self._reachable.pop(next(iter(self._reachable)))
        return self._reachable[key]

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """A seeded reset always draws the seed's own episode (evaluation). An unseeded one (a
        training sampler's auto-reset) stays in the current house for `episodes_per_house`
        episodes and at least `min_steps_per_house` steps: building a house costs ~25 steps'
        worth of time, so training amortises it even when its episodes last one step (an agent
        that learned to call Done at once built a house every 8 steps)."""
        super().reset(seed=seed)
        stay = (
            seed is None
            and self._episode is not None
            and (
                self._house_episodes < self.episodes_per_house or self._house_steps < self.min_steps_per_house
            )
        )
        previous = self._episode.house_index if self._episode is not None else None
        self._episode = self.sample_episode(
            self.np_random, previous if stay else None, feasible=seed is not None
        )
        # The counters follow the house actually drawn: a stay that found no start moved on.
        stayed = stay and self.episode.house_index == previous
        self._house_episodes = self._house_episodes + 1 if stayed else 1
        if not stayed:
            self._house_steps = 0
        # here, not in sample_episode: preview() must not move it
        self._scene = self._navscene(self.episode.house_index)
        self._load(self.episode.house_index)
        self._draw_materials(seed)
        self._look()
        return self._obs(), self._info(False)

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        ep, scene = self.episode, self.scene
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {len(ACTIONS)}), got {action!r}")
        name = ACTIONS[int(action)]
        previous = ep.pose
        pose, ok = apply_action(previous, name, self.domain.motion, scene.obstacles)
        ep.path_length += float(np.hypot(pose.x - ep.pose.x, pose.y - ep.pose.y))
        ep.pose, ep.steps = pose, ep.steps + 1
        self._house_steps += 1
        ep.invalid += not ok
        ep.positions.append((pose.x, pose.y))
        ep.actions.append(int(action))
        rw = self.domain.reward
        distance = scene.distance(ep.goal, pose.x, pose.y)
        measure = scene.straight_distance(ep.goal, pose.x, pose.y) if rw.straight_line else distance
        closest = ep.measure if ep.closest is None else ep.closest
        reward = rw.step_penalty + rw.shaping_term(ep.measure, closest, measure)
        ep.distance, ep.measure, ep.closest = distance, measure, min(closest, measure)
        if rw.coverage:
            cell = rw.coverage_cell_of(pose.x, pose.y)
            ep.visits[cell] = ep.visits.get(cell, 0) + 1
            reward += rw.coverage_term(ep.visits[cell], ep.steps)
        if pose != previous:
            # Done, a blocked move and a look past the pitch limit leave the pose as it was, and so
            # the frame: rendering it again cost a third of a random agent's env time.
            self._look()
        terminated = False
        if name == "Done":
            ep.success = self._goal_seen()
            reward += rw.success if ep.success else rw.failed_stop
            terminated = ep.success or self.failed_done_ends
        truncated = not terminated and ep.steps >= self.domain.max_steps
        return self._obs(), float(reward), terminated, truncated, self._info(not ok)

    def observe(self, pose: Pose) -> np.ndarray:
        """The frame slot's content at `pose`: the RGB frame, or the semantic frame (privileged)."""
        return self._observe(pose)[0]

    def _observe(self, pose: Pose) -> tuple[np.ndarray, np.ndarray | None]:
        """The frame at `pose` and its object ids per pixel (None where the sim gives none)."""
        if self.observation == "rgb":
            frame = self.sim.render(pose, self.domain.motion.turn_deg)
            return frame.rgb, frame.ids
        ids, depth = self.sim.semantic(pose, self.domain.motion.turn_deg)  # type: ignore[attr-defined]  # not part of NavSim: a sim that renders none is refused in __init__
        return semantic_frame(ids, depth, self.scene.classes), ids

    def _look(self) -> None:
        """Render the current pose's frame, and keep its object ids for `goal_in_view`."""
        self._frame, self._frame_ids = self._observe(self.episode.pose)

    def _goal_seen(self) -> bool:
        """A goal instance within reach has enough pixels in the visibility segmentation."""
        ep, scene = self.episode, self.scene
        h = self.domain.camera.height
        near = [
            inst
            for inst in scene.instances[ep.goal]
            if inst.camera_distance(ep.pose.x, ep.pose.y, h) <= SUCCESS_DISTANCE
        ]
        # The distance test is free; the segmentation render (~6 ms at 128 px) is not.
        return bool(near) and self._any_visible(near)

    def _any_visible(self, instances: list[Instance]) -> bool:
        """Does any of `instances` show enough pixels from the current pose? One segmentation render
        for the last scene and pose asked: the stop label, the view label and the exploring teacher
        all ask at the same state."""
        pose = self.episode.pose
        if self._visible_at is None or self._visible_at[0] is not self.scene or self._visible_at[1] != pose:
            self._visible_at = (self.scene, pose, self.sim.visible(pose, self.domain.motion.turn_deg))
        visible = self._visible_at[2]
        return any(visible.get(inst.object_id, 0) >= self.domain.min_visible_pixels for inst in instances)

    def _obs(self) -> dict:
        return {"rgb": self._frame, "goal": self.domain.goal_categories.index(self.episode.goal)}

    def _info(self, invalid: bool) -> dict:
        ep = self.episode
        return {
            "goal": ep.goal,
            "house": ep.house_index,
            "position": (ep.pose.x, ep.pose.y),
            "heading_deg": ep.pose.heading * self.domain.motion.turn_deg,
            "horizon_deg": ep.pose.horizon,
            "distance": ep.distance,
            "invalid": invalid,
            "success": ep.success,
        }

    def render(self) -> np.ndarray | None:
        return self._frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self.sim.close()

    # -- privileged -------------------------------------------------------------------------

    def goal_mapping(self) -> dict[str, int]:
        """This env's goal set by name, with each category's index among the 16 pretraining ones,
        so an agent's goal embedder can be pruned by name, not by position."""
        return {name: GOAL_CATEGORIES.index(name) for name in self.domain.goal_categories}

    def half_fov_deg(self) -> float:
        return self.domain.camera.vfov_deg / 2

    def goal_in_view(self) -> bool:
        """Whether an instance of the goal category shows, at any distance, in the agent's own frame
        (privileged: the goal-in-view label, and the searching teachers' switch to approaching).

        Read from the frame render's own segmentation where the sim gives one (PyBullet's
        TinyRenderer fills it in the same pass: +0.03 ms on a 2.1 ms 64 px frame), so it asks
        exactly what the agent could see; a separate `visibility_resolution` render (6.75 ms at
        128 px) was most of a searching teacher's time, and labelled goals too small for the
        frame to show. Elsewhere, the visibility segmentation."""
        instances = self.scene.instances.get(self.episode.goal, [])
        ids, least = self._frame_ids, self.domain.min_visible_pixels
        if ids is None:
            return self._any_visible(instances)
        return any(int(np.count_nonzero(ids == inst.object_id)) >= least for inst in instances)

    def would_succeed(self) -> bool:
        """Whether Done from the current pose would succeed (privileged: for probes and diagnoses)."""
        return self._goal_seen()

    def expert_plan(self, objective: Literal["actions", "moves"] = "actions") -> Plan:
        """Shortest plan from the current pose (privileged state: for the expert and metrics)."""
        # Moves cost a little more than turns: among near-fewest-action plans the expert walks the
        # shortest way, so it scores close to 1 on SPL and SEL at once.
        return plan(
            self.scene,
            self.episode.pose,
            self.episode.goal,
            self.half_fov_deg(),
            objective,
            move_cost=EXPERT_MOVE_COST,
        )

    def teacher_plan(self) -> Plan:
        """The expert's plan from the current pose, found by A* guided by this goal's cost-to-go table
        (built once per house and goal, ~0.2 s): what the imitation teacher replans with, in a few ms."""
        ep = self.episode
        key = (ep.house_index, ep.goal)
        table = self._tables.get(key)
        if table is None:
            while len(self._tables) >= TABLES_CACHED:
                self._tables.pop(next(iter(self._tables)))
            table = self._tables[key] = CostToGo(
                self._navscene(ep.house_index), ep.goal, self.half_fov_deg(), EXPERT_MOVE_COST
            )
        try:
            return plan(
                self.scene,
                ep.pose,
                ep.goal,
                self.half_fov_deg(),
                "actions",
                move_cost=EXPERT_MOVE_COST,
                guide=lambda p: table.value(p.x, p.y, p.heading),
            )
        except NoPlan:  # the snapped table can miss a way the real motion has: search without it
            return self.expert_plan()

    def reference(self) -> tuple[float, int]:
        """(l_i, w_i) of this episode: shortest travelable path (m) and fewest actions from its start."""
        ep, d = self.episode, self.domain
        if ep._reference is None:
            # The frame size does not enter (the expert plans on geometry); a user's house
            # (house_spec) has no seed that fixes its geometry, so it is never shared.
            key = None
            if self.house_spec is None:
                key = (
                    d.name,
                    self.split,
                    self.house_seed(ep.house_index),
                    d.motion,
                    d.camera.height,
                    d.camera.vfov_deg,
                    d.goal_categories,
                    ep.goal,
                    ep.start,
                )
            ep._reference = _recall(key)
            if ep._reference is None:
                moves = plan(self.scene, ep.start, ep.goal, self.half_fov_deg(), "moves")
                fewest = plan(self.scene, ep.start, ep.goal, self.half_fov_deg(), "actions")
                ep._reference = (moves.moves * d.motion.step, fewest.length)
                _remember(key, ep._reference)
        return ep._reference
