"""Material randomisation (domain.material_randomization): training episodes may re-draw every
object's colour and texture, evaluation episodes never; the episodes themselves do not change."""

from __future__ import annotations

import numpy as np
import pytest

from domains.registry import make_env
from domains.task import EpisodeOptions


def _first_frames(p: float, split: str, seeds: range) -> tuple[list[np.ndarray], list]:
    env = make_env("pybullet-houses", split, resolution=48, episodes=EpisodeOptions(material_randomization=p))
    frames, episodes = [], []
    for s in seeds:
        frames.append(env.reset(seed=s)[0]["rgb"])
        episodes.append((env.episode.house_index, env.episode.goal, env.episode.start))
    env.close()
    return frames, episodes


def test_training_episodes_get_new_materials_and_keep_their_houses_goals_and_starts() -> None:
    plain, eps_plain = _first_frames(0.0, "train", range(4))
    drawn, eps_drawn = _first_frames(1.0, "train", range(4))
    assert eps_plain == eps_drawn
    assert all(not np.array_equal(a, b) for a, b in zip(plain, drawn))
    again, _ = _first_frames(1.0, "train", range(4))
    assert all(np.array_equal(a, b) for a, b in zip(drawn, again)), (
        "a seeded episode's materials are its seed's"
    )


def test_evaluation_splits_never_change_their_look() -> None:
    plain, _ = _first_frames(0.0, "val", range(3))
    drawn, _ = _first_frames(1.0, "val", range(3))
    assert all(np.array_equal(a, b) for a, b in zip(plain, drawn))


def test_an_episode_without_a_draw_gets_the_houses_own_materials_back() -> None:
    env = make_env(
        "pybullet-houses",
        "train",
        resolution=48,
        house=3,
        episodes=EpisodeOptions(material_randomization=1.0),
    )
    plain = make_env("pybullet-houses", "train", resolution=48, house=3)
    env.reset(seed=0)
    assert env._materials_drawn  # one house throughout: the next reset restores, it does not rebuild
    env.material_randomization = 1e-12  # the next draw keeps the house's own look
    a, b = env.reset(seed=1)[0]["rgb"], plain.reset(seed=1)[0]["rgb"]
    env.close()
    plain.close()
    assert np.array_equal(a, b)


def test_a_domain_that_cannot_redraw_materials_refuses() -> None:
    with pytest.raises(ValueError, match="cannot re-draw materials"):
        make_env("sapien-scenes", "train", resolution=32, episodes=EpisodeOptions(material_randomization=0.8))
