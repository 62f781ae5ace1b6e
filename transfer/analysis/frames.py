"""The frame set the representation analyses read: frames from held-out houses, each with its
goal and the simulator's own labels for the paper's four probing tasks (section 4.3).

Frames are the states of seeded episodes walked by the teacher's plan with random turns mixed
in (`TURN_PROB`), so the set holds both approach views (the goal near and in view, where Done
succeeds) and search views (the goal elsewhere), as an agent meets them. Every other step is
kept, so neighbouring frames of one walk are not near-copies.

    objects        (N, O) 1 where an instance of object category o shows (every category the houses hold)
    goal_presence  (N, G) 1 where an instance of goal category g shows (the domain's goal set)
    visible        (N,)   1 where Done would succeed: the task's own test (goal seen, within 1 m)
    distance       (N,)   metres from the camera to the nearest instance of the frame's goal (the success test's distance)

"Shows" is the success test's own: at least `min_visible_pixels` in the visibility segmentation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from domains.registry import make_env
from domains.task import EpisodeOptions, ObjectNavEnv
from transfer.errors import UserError

TURN_PROB = 0.3  # a random turn instead of the plan's action: views the plan alone would never show
KEEP_EVERY = 2  # every other step of a walk
EPISODES_PER_HOUSE = 8
# the paper's 5-way distance task: [0, 1), ..., [4, 5) m; farther is left out
DISTANCE_BINS = (
    1.0,
    2.0,
    3.0,
    4.0,
    5.0,
)
MIN_FRAMES = 64  # fewer cannot be split into fit and score houses with both classes of a task present


@dataclass(frozen=True)
class FrameSet:
    domain: str
    split: str
    frames: np.ndarray  # (N, R, R, 3) uint8
    goals: tuple[str, ...]  # (N,) the goal category of each frame's episode
    houses: np.ndarray  # (N,) house index within the split
    categories: tuple[str, ...]  # the object categories `objects` has a column for
    goal_set: tuple[str, ...]  # the domain's goal categories, `goal_presence`'s columns
    objects: np.ndarray  # (N, O) bool
    goal_presence: np.ndarray  # (N, G) bool
    visible: np.ndarray  # (N,) bool
    distance: np.ndarray  # (N,) float, metres

    def __len__(self) -> int:
        return len(self.goals)

    def distance_bin(self) -> np.ndarray:
        """(N,) 0..4: the 1 m bin of each frame's goal distance, -1 at 5 m or farther (left out of that task)."""
        bins = np.searchsorted(np.asarray(DISTANCE_BINS), self.distance, side="right")
        return np.where(self.distance < DISTANCE_BINS[-1], bins, -1)

    def fit_mask(self) -> np.ndarray:
        """(N,) True for the fitting houses: every other house of the set, in index order; the rest are scored."""
        order = {h: i for i, h in enumerate(sorted(set(self.houses.tolist())))}
        return np.array([order[h] % 2 == 0 for h in self.houses.tolist()])


def labels_at(env: ObjectNavEnv, categories: dict[int, str]) -> tuple[set[str], bool, float]:
    """The categories showing from the current pose, whether Done would succeed, the goal's distance."""
    ep, scene = env.episode, env.scene
    visible = env.sim.visible(ep.pose, env.domain.motion.turn_deg)
    showing = {
        categories[oid]
        for oid, px in visible.items()
        if px >= env.domain.min_visible_pixels and oid in categories
    }
    h = env.domain.camera.height
    distance = min(
        (inst.camera_distance(ep.pose.x, ep.pose.y, h) for inst in scene.instances.get(ep.goal, [])),
        default=np.inf,
    )
    return showing, env.would_succeed(), float(distance)


def collect_frames(domain: str, split: str, n: int, seed: int = 0, resolution: int = 64) -> FrameSet:
    """`n` labelled frames from `split`'s houses of `domain`, reproducible from `seed`."""
    if n < MIN_FRAMES:
        raise UserError(f"--frames {n} is too few to fit a probe; allowed: at least {MIN_FRAMES}")
    env = make_env(
        domain, split, resolution=resolution, episodes=EpisodeOptions(episodes_per_house=EPISODES_PER_HOUSE)
    )
    rng = np.random.default_rng(seed)
    frames: list[np.ndarray] = []
    goals: list[str] = []
    houses: list[int] = []
    shown: list[set[str]] = []
    visible: list[bool] = []
    distance: list[float] = []
    all_categories: set[str] = set()
    turns = [env.actions.index("RotateLeft"), env.actions.index("RotateRight")]
    try:
        obs, _ = env.reset(seed=seed)
        while len(frames) < n:
            categories = {o.id: o.category for o in env.scene.house.objects}
            all_categories |= set(categories.values())
            for step in range(env.domain.max_steps):
                if step % KEEP_EVERY == 0:
                    labels = labels_at(env, categories)
                    frames.append(obs["rgb"])
                    goals.append(env.episode.goal)
                    houses.append(env.episode.house_index)
                    shown.append(labels[0])
                    visible.append(labels[1])
                    distance.append(labels[2])
                    if len(frames) == n:
                        break
                actions = env.teacher_plan().actions
                if not actions or actions[0] == "Done":
                    break  # at the goal: the walk's last view is kept above
                action = int(rng.choice(turns)) if rng.random() < TURN_PROB else env.actions.index(actions[0])
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
            obs, _ = env.reset()
    finally:
        env.close()
    cats = tuple(sorted(all_categories))
    goal_set = tuple(env.domain.goal_categories)
    return FrameSet(
        domain=domain,
        split=split,
        frames=np.stack(frames),
        goals=tuple(goals),
        houses=np.asarray(houses),
        categories=cats,
        goal_set=goal_set,
        objects=np.array([[c in s for c in cats] for s in shown], dtype=bool),
        goal_presence=np.array([[g in s for g in goal_set] for s in shown], dtype=bool),
        visible=np.asarray(visible, dtype=bool),
        distance=np.asarray(distance, dtype=np.float64),
    )
