"""The ObjectNav env contract on the real PyBullet domain."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import domains.task as task
from domains.expert import plan
from domains.geometry import collides
from domains.registry import DomainError, domain_spec, make_env
from domains.task import ACTIONS, EpisodeOptions, ObjectNavEnv, Reward


def test_no_agent_walks_through_a_wall() -> None:
    """Random walkers never end a step overlapping an obstacle, nor jump across a wall."""
    env = make_env("pybullet-houses", "train", resolution=16)
    rng = np.random.default_rng(0)
    blocked = 0
    for episode in range(6):
        env.reset(seed=episode)
        walls = np.array([[w.x0, w.y0, w.x1, w.y1] for w in env.scene.house.walls])
        prev = env.episode.pose
        for _ in range(250):
            _, _, term, trunc, info = env.step(int(rng.choice([0, 0, 0, 1, 2])))
            pose = env.episode.pose
            assert not collides(pose.x, pose.y, env.scene.obstacles.rects, env.domain.motion.radius)
            # Independently of the obstacle list: the agent is inside some room, clear of its walls.
            assert any(
                r.x0 + 0.06 + 0.18 <= pose.x + 1e-9 <= r.x1 - 0.06 - 0.18 + 2e-9
                or r.y0 + 0.06 + 0.18 <= pose.y + 1e-9 <= r.y1 - 0.06 - 0.18 + 2e-9
                for r in env.scene.house.rooms
                if r.x0 < pose.x < r.x1 and r.y0 < pose.y < r.y1
            )
            # The segment walked crosses no wall: sample it densely.
            for t in np.linspace(0, 1, 11):
                x, y = prev.x + t * (pose.x - prev.x), prev.y + t * (pose.y - prev.y)
                assert not collides(x, y, walls, 0.0 + 1e-9)
            blocked += info["invalid"]
            prev = pose
    assert blocked > 0  # the walkers did run into things, and were stopped


def test_every_sampled_episode_goal_is_reachable() -> None:
    env = make_env("pybullet-houses", "train", resolution=16)
    for seed in range(60):
        env.reset(seed=seed)
        ep = env.episode
        assert ep.goal in env.scene.instances
        assert np.isfinite(ep.distance) and ep.distance > 0.5
    for seed in range(12):  # and the motion lattice really gets there: a plan, replayed, succeeds
        env.reset(seed=seed)
        assert plan(env.scene, env.episode.start, env.episode.goal, env.half_fov_deg(), "moves").moves > 0
        for a in (
            env.teacher_plan().actions
        ):  # the guided expert's (ms a plan; the exact search's cost is SPL's, tested in test_expert)
            _, _, term, _, info = env.step(ACTIONS.index(a))
        assert term and info["success"]


def test_episodes_start_looking_down_as_the_papers_code_starts_them() -> None:
    """procthor-rl teleports every episode's agent to horizon 30; so do both domains. From there the
    frame's bottom row shows the floor under a metre ahead; from a level camera, 1.41 m."""
    from domains.semantic import FLOOR, decode

    for name in ("pybullet-houses", "sapien-scenes"):
        assert domain_spec(name).start_horizon == 30
    nearest = {}
    for horizon in (30, 0):
        env = ObjectNavEnv(
            replace(domain_spec("pybullet-houses", 32), start_horizon=horizon), "val", observation="semantic"
        )
        depths = []
        for seed in range(6):
            obs, _ = env.reset(seed=seed)
            assert env.episode.start.horizon == env.episode.pose.horizon == horizon
            classes, depth = decode(obs["rgb"])
            depths.extend(depth[-1][classes[-1] == FLOOR])
        env.close()
        nearest[horizon] = float(np.median(depths))
    assert nearest[30] < 1.0 < 1.3 < nearest[0] < 1.5, nearest


def test_a_start_horizon_off_the_look_lattice_is_refused() -> None:
    spec = domain_spec("pybullet-houses")
    for bad in (15, 90, -60):
        with pytest.raises(ValueError, match="start_horizon .* allowed: multiples of 30 from -30 to 60"):
            replace(spec, start_horizon=bad)


def test_reward_success_and_invalid_accounting() -> None:
    env = make_env("pybullet-houses", "val", resolution=32, reward=Reward(shaping="delta"))
    env.reset(seed=3)
    d0 = env.episode.distance
    _, r, term, trunc, info = env.step(ACTIONS.index("RotateLeft"))
    assert r == pytest.approx(-0.01) and not term and not info["invalid"]
    _, r, term, _, info = env.step(ACTIONS.index("Done"))  # far from the goal: failure, no bonus
    assert term and not info["success"] and r == pytest.approx(-0.01)
    assert env.episode.distance == pytest.approx(d0)
    env.reset(seed=3)
    total = 0.0
    for a in env.expert_plan().actions:
        _, r, term, _, info = env.step(ACTIONS.index(a))
        total += r
    assert term and info["success"]
    steps = env.episode.steps
    # -0.01 a step, +10, and the shaping telescopes to the initial geodesic distance.
    assert total == pytest.approx(-0.01 * steps + 10 + d0, abs=1e-6)
    env.close()


@pytest.mark.parametrize("positive_only", [False, True])
def test_shaping_telescopes_to_the_distance_gained(positive_only: bool) -> None:
    """Over an episode the delta shaping sums to d0 - d_end, the positive-only one to d0 - min d:
    walking away and back earns nothing twice. A failed Done adds `failed_stop`."""
    env = make_env(
        "pybullet-houses",
        "val",
        resolution=32,
        reward=Reward(shaping="positive_only" if positive_only else "delta", failed_stop=-0.5),
    )
    env.reset(seed=4)
    rng = np.random.default_rng(0)
    distances, total = [env.episode.distance], 0.0
    for a in rng.choice(
        [ACTIONS.index(n) for n in ("MoveAhead", "RotateLeft", "RotateRight")], size=60, p=[0.6, 0.2, 0.2]
    ):
        _, r, term, trunc, info = env.step(int(a))
        assert not (term or trunc)
        distances.append(info["distance"])
        total += r
    _, r, term, _, info = env.step(ACTIONS.index("Done"))
    total += r
    assert term
    gained = distances[0] - (min(distances) if positive_only else distances[-1])
    assert not info["success"]
    assert total == pytest.approx(-0.01 * 61 + gained - 0.5, abs=1e-6)
    # the walk ended away from its closest point, so the two shapings differ here
    assert distances[-1] > min(distances) + 0.5
    env.close()


def test_would_succeed_is_the_outcome_a_done_would_have(env: ObjectNavEnv) -> None:
    env.reset(seed=3)
    assert not env.would_succeed()  # the start is at least 0.5 m out of reach
    *moves, last = env.expert_plan().actions
    for a in moves:
        env.step(ACTIONS.index(a))
    assert last == "Done" and env.would_succeed()
    *_, info = env.step(ACTIONS.index("Done"))
    assert info["success"]


def test_truncates_at_max_steps() -> None:
    spec = replace(domain_spec("pybullet-houses", 16), max_steps=5)
    env = ObjectNavEnv(spec, "val")
    env.reset(seed=0)
    for _ in range(5):
        _, _, term, trunc, _ = env.step(ACTIONS.index("RotateLeft"))
    assert trunc and not term


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"name": "habitat"}, "unknown domain 'habitat'; allowed: pybullet-houses"),
        ({"split": "dev"}, "allowed: train, val, test"),
        ({"resolution": 2000}, "allowed: integers 16 to 1024"),
        ({"house": 5000, "split": "val"}, "allowed: 0 to 999"),
    ],
)
def test_bad_arguments_fail_at_construction(kwargs: dict, fragment: str) -> None:
    args = {"name": "pybullet-houses", **kwargs}
    with pytest.raises(DomainError, match=fragment):
        make_env(**args)


def test_max_start_distance_caps_the_starts() -> None:
    env = make_env("pybullet-houses", "train", resolution=16, episodes=EpisodeOptions(max_start_distance=1.5))
    for seed in range(30):
        env.reset(seed=seed)
        assert 0.5 < env.episode.distance <= 1.5 + 1e-9


def test_min_start_distance_can_admit_starts_inside_the_reach_region() -> None:
    env = make_env(
        "pybullet-houses",
        "train",
        resolution=16,
        episodes=EpisodeOptions(max_start_distance=0.3, min_start_distance=-1.0),
    )
    distances = []
    for seed in range(30):
        env.reset(seed=seed)
        distances.append(env.episode.distance)
    assert max(distances) <= 0.3 + 1e-9 and min(distances) == 0.0


def test_a_done_out_of_reach_renders_no_segmentation_and_a_done_in_reach_does(
    env: ObjectNavEnv, monkeypatch
) -> None:
    calls = []
    real = env.sim.visible
    monkeypatch.setattr(env.sim, "visible", lambda *a: calls.append(a) or real(*a))
    env.reset(seed=3)  # starts are out of reach by construction
    _, _, term, _, info = env.step(ACTIONS.index("Done"))
    assert term and not info["success"] and calls == []
    env.reset(seed=3)
    for a in env.expert_plan().actions:
        _, _, term, _, info = env.step(ACTIONS.index(a))
    assert term and info["success"] and len(calls) == 1  # in reach: the segmentation decides


def test_an_unchanged_pose_keeps_a_frame_equal_to_a_fresh_render(env: ObjectNavEnv) -> None:
    env.reset(seed=5)
    blocked = 0
    for _ in range(60):  # walk ahead into whatever is in the way
        obs, _, _, _, info = env.step(ACTIONS.index("MoveAhead"))
        if info["invalid"]:
            blocked += 1
            assert np.array_equal(
                obs["rgb"], env.sim.render(env.episode.pose, env.domain.motion.turn_deg).rgb
            )
    assert blocked > 0
    before = obs["rgb"].copy()
    obs, *_ = env.step(ACTIONS.index("Done"))
    assert np.array_equal(obs["rgb"], before)


@pytest.mark.parametrize("min_steps, houses_after_12_dones", [(0, 6), (5, 3)])
def test_a_house_is_kept_for_its_episodes_and_at_least_its_minimum_steps(
    min_steps: int, houses_after_12_dones: int
) -> None:
    env = make_env(
        "pybullet-houses",
        "train",
        resolution=16,
        episodes=EpisodeOptions(episodes_per_house=2, min_steps_per_house=min_steps),
    )
    env.reset(seed=0)
    houses = [env.episode.house_index]
    for _ in range(11):  # one-step episodes, as a policy collapsed onto Done plays them
        env.step(ACTIONS.index("Done"))
        env.reset()
        houses.append(env.episode.house_index)
    changes = sum(a != b for a, b in zip(houses, houses[1:]))
    # min 0: a new house every 2 episodes (6 houses; a redraw of the same index is possible but not with this seed);
    # min 5: a house is left at the first reset after 5 steps there (5 one-step episodes): 5 + 5 + 2.
    assert changes + 1 == houses_after_12_dones
    env.close()


def test_a_preview_leaves_the_running_episodes_scene_alone() -> None:
    env = make_env("pybullet-houses", "val", resolution=16)
    env.reset(seed=0)
    scene = env.scene
    other = next(s for s in range(1, 50) if env.preview(s).house_index != env.episode.house_index)
    env.preview(other)
    assert env.scene is scene
    env.close()


def test_the_l2_shaping_pays_only_a_new_closest_straight_line_distance_to_a_goal_centre() -> None:
    """procthor-rl's training shaping: max(closest - d, 0), d the camera's 3D distance to the nearest instance's box centre."""
    import math

    env = make_env("pybullet-houses", "val", resolution=32)  # the default reward is this one
    assert env.domain.reward.shaping == "l2_positive_only"
    env.reset(seed=4)
    ep, scene, h = env.episode, env.scene, env.domain.camera.height

    def by_hand(x: float, y: float) -> float:
        return min(math.dist((x, y, h), inst.center) for inst in scene.instances[ep.goal])

    closest = by_hand(ep.pose.x, ep.pose.y)
    assert ep.measure == pytest.approx(closest)
    rng, paid, both = np.random.default_rng(1), [], 0
    for a in rng.choice([0, 0, 1, 2], size=80):
        _, r, term, trunc, _ = env.step(int(a))
        d = by_hand(env.episode.pose.x, env.episode.pose.y)
        expected = max(closest - d, 0.0)
        assert r == pytest.approx(-0.01 + expected, abs=1e-9)
        paid.append(expected > 0)
        both += d > closest + 1e-9  # steps that moved away: paid nothing, not a negative
        closest = min(closest, d)
    assert any(paid) and both > 0
    env.close()


def test_a_failed_done_can_leave_the_episode_running() -> None:
    """failed_done_ends=False: a failed Done costs failed_stop and the episode goes on; a good Done still ends it."""
    env = make_env(
        "pybullet-houses",
        "val",
        resolution=32,
        reward=Reward(shaping="delta", failed_stop=-0.05),
        episodes=EpisodeOptions(failed_done_ends=False),
    )
    env.reset(seed=3)
    _, r, term, trunc, info = env.step(ACTIONS.index("Done"))
    assert not term and not trunc and not info["success"] and r == pytest.approx(-0.01 - 0.05)
    assert env.episode.steps == 1
    for a in env.expert_plan().actions:
        _, r, term, _, info = env.step(ACTIONS.index(a))
    assert term and info["success"] and r > 9
    env.close()


def test_the_coverage_bonus_counts_visits_per_cell() -> None:
    """coverage / n * decay^t, n the steps so far ending in the agent's cell (this one included)."""
    reward = Reward(
        shaping="delta", shaping_weight=0.0, coverage=0.25, coverage_cell=2.5, coverage_decay=0.995
    )
    assert reward.coverage_cell_of(0.1, 0.1) == (0, 0) and reward.coverage_cell_of(-0.1, 2.6) == (-1, 1)
    assert reward.coverage_term(1, 1) == pytest.approx(0.25 * 0.995)
    assert reward.coverage_term(4, 10) == pytest.approx(0.25 / 4 * 0.995**10)
    env = make_env("pybullet-houses", "val", resolution=32, reward=reward)
    env.reset(seed=3)
    cell = reward.coverage_cell_of(env.episode.pose.x, env.episode.pose.y)
    for t in range(1, 4):  # turning in place: the same cell, visits 1, 2, 3
        _, r, *_ = env.step(ACTIONS.index("RotateLeft"))
        assert r == pytest.approx(-0.01 + 0.25 / t * 0.995**t)
    assert env.episode.visits == {cell: 3}
    assert Reward().coverage_term(1, 1) == 0.0  # off by default (the paper)
    env.close()


def test_importing_the_package_registers_envs_that_reuse_houses() -> None:
    """A gymnasium client gets the project's house reuse, through gymnasium's `module:id` form."""
    import gymnasium as gym

    import domains
    from domains.registry import DOMAINS
    from transfer.config import DomainConfig

    assert domains.DOMAIN_NAMES == tuple(DOMAINS)
    assert (DomainConfig().episodes_per_house, DomainConfig().min_steps_per_house) == (
        domains.EPISODES_PER_HOUSE,
        domains.MIN_STEPS_PER_HOUSE,
    )
    env = gym.make("domains:transfer/pybullet-houses-v0", resolution=16)
    try:
        inner = env.unwrapped
        assert (inner.episodes_per_house, inner.min_steps_per_house) == (
            domains.EPISODES_PER_HOUSE,
            domains.MIN_STEPS_PER_HOUSE,
        )
        env.reset(seed=0)
        house = inner.episode.house_index
        for _ in range(3):  # Done at once, three times: still the same house
            env.step(3)
            env.reset()
            assert inner.episode.house_index == house
    finally:
        env.close()


def test_references_are_shared_across_envs_by_what_fixes_them(monkeypatch: pytest.MonkeyPatch) -> None:
    """A second env meeting the same seeded episode (another agent, checkpoint or trial) reuses
    SPL's and SEL's references instead of searching again; another frame size shares them too."""
    monkeypatch.setattr(task, "_REFERENCES", type(task._REFERENCES)())
    calls: list[str] = []
    real = task.plan
    monkeypatch.setattr(
        task,
        "plan",
        lambda *a, **k: calls.append(a[4] if len(a) > 4 else k.get("objective", "actions")) or real(*a, **k),
    )
    first = make_env("pybullet-houses", "val", resolution=16)
    first.reset(seed=3)
    ref = first.reference()
    assert calls == ["moves", "actions"]
    again = make_env("pybullet-houses", "val", resolution=32)
    again.reset(seed=3)
    assert again.reference() == ref and calls == ["moves", "actions"]  # served from the cache
    plan_again = real(again.scene, again.episode.start, again.episode.goal, again.half_fov_deg(), "actions")
    assert plan_again.length == ref[1]  # and it is what a fresh search finds
    again.reset(seed=4)
    again.reference()
    assert calls == ["moves", "actions", "moves", "actions"]  # another episode: searched
    # A user's house has no seed that fixes it: never taken from, nor put into, the cache.
    custom = ObjectNavEnv(domain_spec("pybullet-houses", 16), "val", house_spec=first.scene.house)
    custom.reset(seed=3)
    custom.reference()
    assert len(calls) == 6 and len(task._REFERENCES) == 2
    for e in (first, again, custom):
        e.close()


def test_goal_in_view_is_whether_the_goal_shows_in_the_agents_own_frame() -> None:
    """Read from the frame render's own segmentation, with no render of its own: on the same walk, an
    RGB env's label is whether the goal's class shows in the semantic (oracle) frame, and never
    says in view where the 128 px visibility render would not."""
    from domains.semantic import decode

    rgb = make_env("pybullet-houses", "val", resolution=32)
    sem = make_env("pybullet-houses", "val", resolution=32, observation="semantic")
    rng = np.random.default_rng(1)
    labels, finer = [], []
    for seed in range(4):
        rgb.reset(seed=seed)
        obs, _ = sem.reset(seed=seed)
        goal_class = task.GOAL_CATEGORIES.index(rgb.episode.goal) + 1
        for _ in range(60):
            real = rgb.sim.visible
            rgb.sim.visible = lambda *a: pytest.fail("goal_in_view rendered a segmentation of its own")
            label = rgb.goal_in_view()
            rgb.sim.visible = real
            assert label == sem.goal_in_view() == bool((decode(obs["rgb"])[0] == goal_class).any())
            labels.append(label)
            # the 128 px visibility render
            finer.append(rgb._any_visible(rgb.scene.instances[rgb.episode.goal]))
            a = int(rng.choice([0, 0, 1, 2]))
            rgb.step(a)
            obs, _, term, trunc, _ = sem.step(a)
            if term or trunc:
                break
    rgb.close(), sem.close()
    labels_, finer_ = np.array(labels), np.array(finer)
    assert 0.1 < labels_.mean() < 0.9  # both kinds of state were met
    assert not (labels_ & ~finer_).any()  # what 32 px shows, 128 px shows too


def test_every_seeded_episode_has_an_expert_plan() -> None:
    """Feasible by construction: the two test episodes whose goal view the agent's motion could not
    reach (seeds 153, a Vase, and 197, a Toilet, before 2026-12-25) and a sample of every split in
    both domains each have an expert plan. probes/episode_feasibility.py walks 200 of each."""
    cases = [("pybullet-houses", "test", (153, 197))] + [
        (d, s, (0, 77)) for d in ("pybullet-houses", "sapien-scenes") for s in ("train", "val", "test")
    ]
    for domain, split, seeds in cases:
        env = make_env(domain, split, resolution=16)
        for seed in seeds:
            env.reset(seed=seed)
            assert env.expert_plan().length > 0, (domain, split, seed)
        env.close()
    old = make_env("pybullet-houses", "test", resolution=16)
    # drawn again, by the seed's own generator
    assert (old.preview(153).goal, old.preview(197).goal) == (
        "Bowl",
        "Television",
    )
    old.close()


def test_a_goal_no_start_can_see_fails_after_one_search_not_one_a_redraw(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A failed feasibility search hands back the states it ran through; a later start among them is
    refused without a search of its own, so a hopeless house fails in one search (it took one per
    redrawn start, up to 100 of them, before)."""
    from houses import closet_house

    import domains.expert as expert

    calls: list[int] = []
    real = expert.plan
    monkeypatch.setattr(expert, "plan", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    env = ObjectNavEnv(domain_spec("pybullet-houses", 16), "val", house_spec=closet_house())
    with pytest.raises(task.EpisodeError, match="reachable from a free start"):
        env.preview(0)
    assert len(calls) == 1
    (explored,) = env._no_view.values()
    assert len(explored) > 1000  # the whole bedroom outside the closet, at the search's 4 cm
