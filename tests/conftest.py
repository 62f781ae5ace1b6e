"""Shared fixtures: small real envs (PyBullet renders for real, at a small resolution for speed)."""

from __future__ import annotations

import os

import pytest

# Under xdist the workers share the cores: give each its share of intra-op threads (before torch
# is imported by any test module; subprocesses inherit it). Two 2-thread torch processes on this
# 2-core machine ran test_ppo_with_a_gru_learns_a_memory_task in 417 s side by side, against 73 s
# with one thread each (the oversubscribed threads wait on each other).
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))))

from domains.registry import make_env
from domains.task import ObjectNavEnv


@pytest.fixture
def env() -> ObjectNavEnv:
    e = make_env("pybullet-houses", "val", resolution=32)
    yield e
    e.close()
