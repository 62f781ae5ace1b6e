"""Helpers the sweep, cluster and DD-PPO tests share: a finished smoke pretrain to adapt from, a
consistent copy of a registry, and the rank process a launcher started."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import torch
from typer.testing import CliRunner

from cli import app
from transfer.runs.store import RunStore

# A smoke-sized sweep trial: its own process for sampling, 128 RL steps, one seed, few episodes.
SMOKE_TRIALS = [
    "--preset",
    "smoke",
    "--set",
    "ppo.workers=0",
    "--set",
    "ppo.total_steps=128",
    "--seeds",
    "0",
    "--val-episodes",
    "2",
    "--test-episodes",
    "3",
]


def smoke_source(folder: Path) -> tuple[Path, str]:
    """A finished smoke pretrain in `folder/runs.db`, trained with one torch thread: (db, run id)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        db = folder / "runs.db"
        result = CliRunner().invoke(app, ["pretrain", "--preset", "smoke", "--db", str(db)])
        assert result.exit_code == 0, result.output
    finally:
        torch.set_num_threads(before)
    (run,) = RunStore.open(db).list_runs("pretrain")
    return db, run["id"]


def copy_registry(db: Path, folder: Path) -> Path:
    """A consistent copy of the registry as `folder/runs.db` (checkpoint paths are absolute, so they stay valid)."""
    folder.mkdir(parents=True, exist_ok=True)
    dst = folder / "runs.db"
    with sqlite3.connect(db) as a, sqlite3.connect(dst) as b:
        a.backup(b)
    return dst


def rank_pid(launcher: int, rank: int) -> int | None:
    """The launched rank's process: a child of the launcher whose environment says RANK=rank."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            env = (entry / "environ").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == launcher and f"RANK={rank}".encode() in env:
            return int(entry.name)
    return None
