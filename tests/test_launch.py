"""transfer.jobs.launch's pure parts: how a failed rank is described, and the environment the ranks inherit."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from transfer.errors import RankFailure, RanksFailed
from transfer.jobs import launch


def test_a_failure_names_rank_pid_and_exit_code_or_signal() -> None:
    e = RanksFailed([RankFailure(1, 4242, 1, None), RankFailure(0, 4241, -9, "SIGKILL")])
    assert str(e) == "rank 1 (pid 4242) ended with exit code 1, rank 0 (pid 4241) ended with signal SIGKILL"
    assert not e.user_error
    assert RanksFailed(
        [RankFailure(0, 1, 2, None), RankFailure(1, 2, 2, None)]
    ).user_error  # every rank refused the input


def test_the_ranks_environment_keeps_a_users_setting_and_is_restored(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.delenv("TRANSFER_TEST_VAR", raising=False)
    with launch._env(OMP_NUM_THREADS="1", TRANSFER_TEST_VAR="x"):
        assert os.environ["OMP_NUM_THREADS"] == "7" and os.environ["TRANSFER_TEST_VAR"] == "x"
    assert os.environ["OMP_NUM_THREADS"] == "7" and "TRANSFER_TEST_VAR" not in os.environ


def test_a_free_port_can_be_bound() -> None:
    port = launch.free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", port))


def test_spawn_refuses_no_ranks() -> None:
    with pytest.raises(ValueError, match="allowed: 1 or more"):
        launch.spawn(["runs"], 0)


_RANK_EXIT = (
    "import atexit, sys\n"
    "atexit.register(lambda: print('finalised', flush=True))\n"
    "sys.argv = ['transfer', 'runs', '--db', sys.argv[1]]\n"
    "from cli import main\n"
    "main()\n"
)


@pytest.mark.parametrize("world", ["1", "2"])
def test_a_rank_leaves_without_finalisation_and_keeps_its_output(tmp_path: Path, world: str) -> None:
    """A rank process skips the interpreter's finalisation (gloo's threads can abort it there) but
    not its output: stdout is a pipe here, so whatever was buffered must be flushed first."""
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "PYTHONUNBUFFERED")}
    proc = subprocess.run(
        [sys.executable, "-c", _RANK_EXIT, str(tmp_path / "runs.db")],
        capture_output=True,
        text=True,
        timeout=60,
        env={**env, "WORLD_SIZE": world},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "status" in proc.stdout and "steps" in proc.stdout, proc.stdout  # the registry's (empty) table
    assert ("finalised" in proc.stdout) == (world == "1")
