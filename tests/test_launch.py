"""transfer.launch's pure parts: how a failed rank is described, and the environment the ranks inherit."""

from __future__ import annotations

import os
import socket

import pytest

from transfer import launch
from transfer.errors import RankFailure, RanksFailed


def test_a_failure_names_rank_pid_and_exit_code_or_signal() -> None:
    e = RanksFailed([RankFailure(1, 4242, 1, None), RankFailure(0, 4241, -9, "SIGKILL")])
    assert str(e) == "rank 1 (pid 4242) ended with exit code 1, rank 0 (pid 4241) ended with signal SIGKILL"
    assert not e.user_error
    assert RanksFailed([RankFailure(0, 1, 2, None), RankFailure(1, 2, 2, None)]).user_error  # every rank refused the input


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
