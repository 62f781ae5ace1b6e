"""The imitation teacher's cost-to-go table, and the guided A* that plans with it."""

from __future__ import annotations

import numpy as np

from domains.cost_to_go import CostToGo
from domains.expert import goal_horizon
from domains.geometry import Pose
from domains.registry import make_env
from domains.task import ACTIONS, EXPERT_MOVE_COST


def test_guided_plans_succeed_and_are_nearly_as_short_as_the_experts() -> None:
    env = make_env("pybullet-houses", "val", resolution=16)
    ratios = []
    for seed in range(12):
        env.reset(seed=seed)
        expert = env.expert_plan()
        guided = env.teacher_plan()
        ratios.append(guided.length / expert.length)
        for a in guided.actions:
            _, _, term, _, info = env.step(ACTIONS.index(a))
        assert term and info["success"], f"seed {seed}"
    # Measured on 30 episodes a split: mean 1.01, at most 1.11 (the table's snapping breaks A*'s admissibility a little).
    assert np.mean(ratios) <= 1.05 and max(ratios) <= 1.2
    env.close()


def test_the_teacher_recovers_from_random_deviations() -> None:
    env = make_env("pybullet-houses", "train", resolution=16)
    rng = np.random.default_rng(0)
    for seed in range(6):
        env.reset(seed=seed)
        term = trunc = False
        while not (term or trunc):
            a = env.teacher_plan().actions[0]
            if rng.random() < 0.3:  # another action than the teacher's, three times in ten
                a = ACTIONS[int(rng.choice([0, 1, 2]))]
            _, _, term, trunc, info = env.step(ACTIONS.index(a))
        assert term and info["success"], f"seed {seed}"
    env.close()


def test_the_table_is_the_finishing_cost_at_goal_states_and_grows_with_distance() -> None:
    env = make_env("pybullet-houses", "val", resolution=16)
    env.reset(seed=1)
    scene, goal = env.scene, env.episode.goal
    table = CostToGo(scene, goal, env.half_fov_deg(), EXPERT_MOVE_COST)
    cx, cy = scene.grid.centers()
    # Done at once: goal in view, level horizon
    level = np.argwhere(np.isfinite(table.values) & (table.values <= 1.0))
    assert len(level) > 0
    for k, r, c in level[:: max(1, len(level) // 20)]:
        assert (
            goal_horizon(scene, Pose(float(cx[r, c]), float(cy[r, c]), int(k), 0), goal, env.half_fov_deg())
            == 0
        )
    start = env.episode.pose
    v0 = table.value(start.x, start.y, start.heading)
    # far from the goal, about the expert's own cost
    assert np.isfinite(v0) and v0 >= env.expert_plan().length * 0.8
    env.close()


def test_goal_states_are_the_experts_own_goal_test_at_every_cell_centre() -> None:
    from domains.cost_to_go import goal_states

    env = make_env("pybullet-houses", "train", resolution=16)
    env.reset(seed=3)
    scene, goal, fov = env.scene, env.episode.goal, env.half_fov_deg()
    cost = goal_states(scene, goal, fov)
    cx, cy = scene.grid.centers()
    # the reach region and a margin around it
    near = np.argwhere(scene.grid.free & (scene.goal_field(goal) <= 0.3))
    assert len(near) > 20
    look = scene.motion.look_deg
    for r, c in near:
        for k in range(scene.motion.n_headings):
            z = goal_horizon(scene, Pose(float(cx[r, c]), float(cy[r, c]), k, 0), goal, fov)
            expected = np.inf if z is None else abs(z) // look + 1
            assert cost[k, r, c] == expected, (r, c, k)
    env.close()
