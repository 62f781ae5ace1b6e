"""`run.keep_checkpoints`: a run keeps its newest N checkpoints, and never one that another row names.

Checked at each save, so a long smoke run holds a few folders, not hundreds. Only folders inside
the run's own checkpoint folder are deleted: a checkpoint imported from a pack or a shipped agent
lives elsewhere and is never touched.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from transfer.runs.folders import checkpoint_dir
from transfer.runs.store import RunStore


def to_drop(steps: list[int], keep: int, named: set[int]) -> list[int]:
    """The steps to delete: all but the newest `keep`, less those named elsewhere. Pure."""
    newest = set(sorted(steps)[-keep:]) if keep > 0 else set(steps)
    return [s for s in sorted(steps) if s not in newest and s not in named]


def prune(store: RunStore, run: str, keep: int | None) -> list[int]:
    """Delete `run`'s checkpoints beyond its newest `keep` (None: keep all); returns the steps deleted."""
    if keep is None:
        return []
    named = store.named_checkpoints(run)
    if named is None:
        return []
    if store.path is None:  # an in-memory registry has no checkpoint folder of its own
        return []
    own = checkpoint_dir(store.path, run).resolve()
    rows = {c["step"]: Path(c["path"]) for c in store.checkpoints(run)}
    dropped = []
    for step in to_drop(list(rows), keep, named):
        if own not in rows[step].resolve().parents:
            continue
        # the row first: a reader never finds a row whose folder is half gone
        store.drop_checkpoint(run, step)
        shutil.rmtree(rows[step], ignore_errors=True)
        dropped.append(step)
    return dropped
