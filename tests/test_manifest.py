"""domains.manifest: episode i is reset(seed=i)'s, written down without rendering; the digest tells manifests apart."""

from __future__ import annotations

import dataclasses

import pytest

from domains.manifest import episode_manifest, manifest_digest
from domains.registry import make_env


@pytest.fixture(scope="module")
def env():
    e = make_env("pybullet-houses", "val", resolution=16)
    yield e
    e.close()


def test_episode_i_is_the_seeded_reset_of_seed_i(env) -> None:
    manifest = episode_manifest(env, 4)
    assert [m.episode for m in manifest] == [m.seed for m in manifest] == [0, 1, 2, 3]
    for m in manifest[:2]:
        env.reset(seed=m.seed)
        ep = env.episode
        assert (m.goal, m.house, m.heading, m.horizon) == (
            ep.goal,
            env.house_seed(ep.house_index),
            ep.start.heading,
            ep.start.horizon,
        )
        assert (m.x, m.y) == (round(ep.start.x, 4), round(ep.start.y, 4))


def test_the_digest_is_stable_and_changes_with_any_episode(env) -> None:
    a, b = episode_manifest(env, 5), episode_manifest(env, 5)
    assert manifest_digest(a) == manifest_digest(b) and len(manifest_digest(a)) == 16
    assert manifest_digest(a[:4]) != manifest_digest(a)
    moved = [*a[:2], dataclasses.replace(a[2], heading=(a[2].heading + 1) % 8), *a[3:]]
    assert manifest_digest(moved) != manifest_digest(a)
    level = [*a[:2], dataclasses.replace(a[2], horizon=0), *a[3:]]  # a level start is another episode
    assert manifest_digest(level) != manifest_digest(a)
