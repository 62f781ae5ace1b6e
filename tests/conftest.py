"""Shared fixtures: small real envs (PyBullet renders for real, at a small resolution for speed)."""

from __future__ import annotations

import pytest

from domains.registry import make_env
from domains.task import ObjectNavEnv


@pytest.fixture
def env() -> ObjectNavEnv:
    e = make_env("pybullet-houses", "val", resolution=32)
    yield e
    e.close()
