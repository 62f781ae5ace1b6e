"""Shared fixtures: small real envs (PyBullet renders for real, at a small resolution for speed)."""

from __future__ import annotations

import os

import pytest

# Under xdist the workers share the cores: give each its share of intra-op threads (before torch
# is imported by any test module; subprocesses inherit it). Two 2-thread torch processes on this
# 2-core machine ran test_ppo_with_a_gru_learns_a_memory_task in 417 s side by side, against 73 s
# with one thread each (the oversubscribed threads wait on each other).
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    os.environ.setdefault(
        "OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    )

from domains.registry import make_env
from domains.task import ObjectNavEnv


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module that trains in-process: OpenMP's spin-waiting threads otherwise
    starve the renderer's on two cores (an adapt took ~25 s instead of ~2 s)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def env() -> ObjectNavEnv:
    e = make_env("pybullet-houses", "val", resolution=32)
    yield e
    e.close()


# The fast tier (`make test-fast`): modules of pure units, no simulator episode and no training
# run; single tests elsewhere may carry @pytest.mark.fast themselves.
FAST_MODULES = {
    "test_backbones",
    "test_codebook_stats",
    "test_collect",
    "test_demo_script",
    "test_frontier",
    "test_geometry",
    "test_gru",
    "test_launch",
    "test_manifest",
    "test_metrics",
    "test_plots",
    "test_progress",
    "test_policy",
    "test_ppo_math",
    "test_refs",
    "test_runs",
    "test_spec",
    "test_table",
}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in FAST_MODULES:
            item.add_marker(pytest.mark.fast)
