"""The SAPIEN target domain: real Vulkan frames, the reduced goal set, the same task contract."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from domains.geometry import apply_action
from domains.registry import DomainError, make_env
from domains.spec import GOAL_CATEGORIES
from domains.task import ObjectNavEnv
from transfer import api

TARGET = ("Bed", "Chair", "HousePlant", "Sofa", "Television", "Toilet")


@pytest.fixture(scope="module")
def sapien_env() -> ObjectNavEnv:
    env = make_env("sapien-scenes", "val", resolution=32)
    yield env
    env.close()


def test_goal_set_is_the_six_and_maps_by_name(sapien_env: ObjectNavEnv) -> None:
    assert sapien_env.domain.goal_categories == TARGET
    assert sapien_env.observation_space["goal"].n == 6
    mapping = sapien_env.goal_mapping()
    assert list(mapping) == list(TARGET)
    assert all(GOAL_CATEGORIES[i] == name for name, i in mapping.items())
    assert sapien_env.actions == ("MoveAhead", "RotateLeft", "RotateRight", "Done", "LookUp", "LookDown")


def test_only_the_six_are_ever_targets_over_200_episodes(sapien_env: ObjectNavEnv) -> None:
    goals = [sapien_env.preview(s).goal for s in range(200)]
    assert set(goals) == set(TARGET)  # all six occur, nothing else
    houses = [sapien_env.domain.generate(s, "val") for s in range(1_050_000, 1_050_040)]
    others = {o.category for h in houses for o in h.objects if o.role == "goal"} - set(TARGET)
    assert others, "other categories appear as distractors"


def test_segmentation_names_scene_objects_and_agrees_with_visibility(sapien_env: ObjectNavEnv) -> None:
    from domains.sim import count_pixels

    seen = False
    for seed in range(5):
        sapien_env.reset(seed=seed)
        pose, turn = sapien_env.episode.pose, sapien_env.domain.motion.turn_deg
        ids = sapien_env.sim.segment(pose, turn)
        assert ids.shape == (sapien_env.domain.camera.visibility_resolution,) * 2
        # Counted independently from the camera's raw entity ids (visible() is count_pixels(segment())).
        entities = sapien_env.sim._vis_cam.get_picture("Segmentation")[:, :, 1].reshape(-1)
        lookup = sapien_env.sim._entity_to_object
        assert count_pixels(ids) == {
            lookup[int(e)]: int(n)
            for e, n in zip(*np.unique(entities, return_counts=True))
            if int(e) in lookup
        }
        assert set(np.unique(ids)) - {-1} <= {o.id for o in sapien_env.scene.house.objects}
        seen |= bool((ids >= 0).any())
    assert seen  # some object is in view in some first frame


def test_expert_is_near_perfect_on_15_val_episodes() -> None:
    m = api.evaluate("sapien-scenes", "expert", "val", episodes=15, resolution=32).summary
    assert m["success_rate"] == 1.0
    assert m["spl"] >= 0.98 and m["sel"] >= 0.98


def _shading_richness(frame: np.ndarray) -> float:
    """Distinct colours per pixel: flat-shaded primitives give few, lit PBR surfaces many."""
    return len(np.unique(frame.reshape(-1, 3), axis=0)) / (frame.shape[0] * frame.shape[1])


def _goal_frames(domain: str, category: str, n: int) -> list[np.ndarray]:
    """The expert's last frame (the goal in view) in the first `n` episodes with that goal."""
    env = make_env(domain, "val", resolution=64)
    frames = []
    try:
        for seed in range(400):
            if env.preview(seed).goal != category:
                continue
            env.reset(seed=seed)
            pose = env.episode.pose
            for action in env.expert_plan().actions[:-1]:  # walked without rendering; the last action is Done
                pose, _ = apply_action(pose, action, env.domain.motion, env.scene.obstacles)
            frames.append(env.observe(pose))
            if len(frames) == n:
                break
    finally:
        env.close()
    return frames


@pytest.mark.parametrize("category", ["Sofa", "Bed", "Chair"])
def test_visual_gap_between_domains_dwarfs_the_gap_within_one(category: str) -> None:
    """Frames showing the same goal category: the shading statistic differs far more across
    domains than within one. (Colour histograms do not separate them: both domains draw
    per-house palettes from wide ranges, so two houses of one domain differ as much in colour.)"""
    stat = {
        d: [_shading_richness(f) for f in _goal_frames(d, category, 6)]
        for d in ("pybullet-houses", "sapien-scenes")
    }
    within = max(np.mean([abs(a - b) for a, b in itertools.combinations(v, 2)]) for v in stat.values())
    between = np.mean([abs(a - b) for a in stat["pybullet-houses"] for b in stat["sapien-scenes"]])
    assert between > 1.5 * within, (between, within)


@pytest.mark.parametrize(
    "goals, fragment",
    [
        ((), "the goal set is empty"),
        (("Bed", "Dragon"), "unknown goal category 'Dragon'"),
        (("Bed", "Bed"), "names a category twice"),
    ],
)
def test_bad_goal_sets_fail_at_construction(goals: tuple[str, ...], fragment: str) -> None:
    with pytest.raises(DomainError, match=fragment):
        make_env("sapien-scenes", "val", goals=goals)


def test_custom_goal_subset_narrows_targets() -> None:
    env = make_env("sapien-scenes", "val", resolution=16, goals=("Bed", "Toilet"))
    assert {env.preview(s).goal for s in range(60)} <= {"Bed", "Toilet"}
    assert env.goal_mapping() == {"Bed": 4, "Toilet": 14}


def test_missing_vulkan_driver_is_one_line_exit_2() -> None:
    """No device (the Vulkan loader pointed at no driver): the user sees what to install, no traceback."""
    import os
    import subprocess
    import sys

    env = {
        **os.environ,
        "VK_ICD_FILENAMES": "/nonexistent/icd.json",
        "VK_DRIVER_FILES": "/nonexistent/icd.json",
    }
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from cli import main; main()",
            "eval",
            "--domain",
            "sapien-scenes",
            "--episodes",
            "1",
        ],
        capture_output=True,
        text=True,
        env=env,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Vulkan device" in lines[0] and "mesa-vulkan-drivers" in lines[0]
    assert "Traceback" not in proc.stderr + proc.stdout


JEMALLOC = "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2"  # the Makefile's; scripts/system-deps.sh installs it

PROBE = """
import ctypes
from domains.allocator import _mallctl, _read
from domains.registry import make_env
fn = _mallctl()
print(_read(fn, "arena.0.dirty_decay_ms", ctypes.c_ssize_t))
env = make_env("sapien-scenes", split="val", resolution=32)
env.reset(seed=0)
env.step(0)
print(_read(fn, "arena.0.dirty_decay_ms", ctypes.c_ssize_t), _read(fn, "arenas.muzzy_decay_ms", ctypes.c_ssize_t))
env.close()
"""


def test_a_sapien_env_turns_jemallocs_decay_back_on_under_never_purge() -> None:
    """Under `make`'s MALLOC_CONF (never purge) a SAPIEN evaluation grew about 350 MB an episode
    (domains/allocator.py); opening a SAPIEN env sets jemalloc's decay back to its defaults."""
    import os
    import subprocess
    import sys

    assert os.path.exists(JEMALLOC), f"{JEMALLOC} is missing: scripts/system-deps.sh installs libjemalloc2"
    env = {**os.environ, "LD_PRELOAD": JEMALLOC, "MALLOC_CONF": "dirty_decay_ms:-1,muzzy_decay_ms:-1"}
    proc = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    before, after = proc.stdout.strip().splitlines()[-2:]
    assert before == "-1" and after == "10000 0"  # jemalloc 5.3's defaults: dirty 10 s, muzzy at once
