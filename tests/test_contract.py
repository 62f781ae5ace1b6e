"""The env contract, for every registered domain: one suite, so domains cannot drift apart."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from domains.registry import DOMAINS, make_env
from domains.task import ACTIONS, EpisodeOptions


@pytest.fixture(params=sorted(DOMAINS))
def domain(request: pytest.FixtureRequest) -> str:
    return request.param


def test_passes_gymnasium_env_checker(domain: str) -> None:
    env = make_env(domain, "val", resolution=32)
    check_env(env, skip_render_check=True)
    env.close()


def test_same_seed_same_first_frame(domain: str) -> None:
    a, b = make_env(domain, "val", resolution=48), make_env(domain, "val", resolution=48)
    fa, ia = a.reset(seed=11)
    fb, ib = b.reset(seed=11)
    assert hashlib.sha256(fa["rgb"].tobytes()).digest() == hashlib.sha256(fb["rgb"].tobytes()).digest()
    assert fa["goal"] == fb["goal"] and ia == ib
    fc, _ = a.reset(seed=12)
    assert not np.array_equal(fc["rgb"], fa["rgb"])
    assert fa["rgb"].shape == (48, 48, 3) and fa["rgb"].dtype == np.uint8
    assert fa["rgb"].std() > 5  # a real rendered view, not a blank image
    fd, _ = a.reset(seed=11)  # and the seed's episode does not depend on what came before
    assert np.array_equal(fd["rgb"], fa["rgb"])


def test_actions_and_spaces_are_shared(domain: str) -> None:
    env = make_env(domain, "val", resolution=16)
    assert env.actions == ACTIONS == ("MoveAhead", "RotateLeft", "RotateRight", "Done", "LookUp", "LookDown")
    assert env.action_space.n == 6
    assert env.observation_space["goal"].n == len(env.domain.goal_categories)
    assert env.observation_space["rgb"].shape == (16, 16, 3)


def test_unseeded_resets_stay_in_a_house_for_episodes_per_house(domain: str) -> None:
    env = make_env(domain, "train", resolution=16, episodes=EpisodeOptions(episodes_per_house=3))
    env.reset(seed=0)
    houses = [env.episode.house_index]
    for _ in range(5):
        env.reset()
        houses.append(env.episode.house_index)
    assert (
        houses[0] == houses[1] == houses[2] and houses[3] == houses[4] == houses[5] and houses[2] != houses[3]
    )
