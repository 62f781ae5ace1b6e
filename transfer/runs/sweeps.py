"""The sweep tables' SQL, beside the store that owns the file:

    sweeps(id, key, config, status, best_lr, summary, finalizer) -- one per distinct sweep command
    trials(sweep, lr, seed, status, run, val_eval, test_eval, pid) -- one per (lr, seed)

transfer.jobs.sweep decides what to run; everything it reads or writes goes through here, each write
one transaction.
"""

from __future__ import annotations

import json
import os
import socket
import time
from typing import Any

from sqlite_utils import Database

from transfer.errors import UserError
from transfer.runs.store import RunStore, pid_alive


def open_sweep(
    store: RunStore, key: str, config: dict[str, Any], lrs: tuple[float, ...], seeds: tuple[int, ...]
) -> str:
    """The sweep of this key (created with its pending trials if new); crashed trials go back to pending."""
    with store.write() as db:
        row = db.execute("SELECT id FROM sweeps WHERE key = ?", [key]).fetchone()
        sweep = row[0] if row else f"s-{key[:8]}"
        if not row:
            db["sweeps"].insert(
                {
                    "id": sweep,
                    "key": key,
                    "config": json.dumps(config),
                    "status": "running",
                    "created": time.time(),
                }
            )
        _insert_trials(db, sweep, lrs, seeds)
    mark_dead(store, sweep)
    with store.write() as db:
        db.execute(
            "UPDATE trials SET status = 'pending', pid = NULL WHERE sweep = ? AND status = 'crashed'", [sweep]
        )
        db.execute("UPDATE sweeps SET status = 'running' WHERE id = ? AND status = 'failed'", [sweep])
    return sweep


def add_trials(store: RunStore, sweep: str, lrs: tuple[float, ...], seeds: tuple[int, ...]) -> None:
    """Pending trials for (lr, seed) pairs the sweep does not have yet (existing ones are left as they are)."""
    with store.write() as db:
        _insert_trials(db, sweep, lrs, seeds)


def _insert_trials(db: Database, sweep: str, lrs: tuple[float, ...], seeds: tuple[int, ...]) -> None:
    """Pending rows for each (lr, seed) pair; a pair the sweep has already is left as it is."""
    db["trials"].insert_all(
        [{"sweep": sweep, "lr": lr, "seed": s, "status": "pending"} for lr in lrs for s in seeds], ignore=True
    )


def mark_dead(store: RunStore, sweep: str) -> None:
    """Trials `running` in a process of this host that is gone: crashed (and their runs, by the store's rule)."""
    store.reap_dead(
        "trials", ("lr", "seed"), {"status": "crashed", "error": "worker died"}, "AND sweep = ?", (sweep,)
    )
    store.mark_crashed()


def claim_trial(store: RunStore, sweep: str) -> tuple[float, int] | None:
    """Atomically take one pending trial for this process; None when none is left."""
    with store.write() as db:
        row = db.execute(
            "SELECT lr, seed FROM trials WHERE sweep = ? AND status = 'pending' ORDER BY lr, seed LIMIT 1",
            [sweep],
        ).fetchone()
        if row is None:
            return None
        db.execute(
            "UPDATE trials SET status = 'running', pid = ?, host = ?, started = ?, attempts = attempts + 1, run = NULL, val_eval = NULL, "
            "error = NULL WHERE sweep = ? AND lr = ? AND seed = ?",
            [os.getpid(), socket.gethostname(), time.time(), sweep, *row],
        )
    return float(row[0]), int(row[1])


def set_trial(store: RunStore, sweep: str, lr: float, seed: int, values: dict[str, Any]) -> None:
    """Update this process's trial (the pid guard: a trial another worker took over is left alone)."""
    sets = ", ".join(f"{k} = ?" for k in values)
    with store.write() as db:
        db.execute(
            f"UPDATE trials SET {sets} WHERE sweep = ? AND lr = ? AND seed = ? AND pid = ?",
            [*values.values(), sweep, lr, seed, os.getpid()],
        )


def crash_trial(store: RunStore, sweep: str, lr: float, seed: int, error: str) -> None:
    """This process's trial recorded crashed, with its one-line error (the same command reruns it)."""
    set_trial(store, sweep, lr, seed, {"status": "crashed", "ended": time.time(), "error": error})


def set_test_eval(store: RunStore, sweep: str, lr: float, seed: int, eval_run: str) -> None:
    with store.write() as db:
        db.execute(
            "UPDATE trials SET test_eval = ? WHERE sweep = ? AND lr = ? AND seed = ?",
            [eval_run, sweep, lr, seed],
        )


def trials(store: RunStore, sweep: str) -> list[dict[str, Any]]:
    """A sweep's trials, by lr then seed."""
    return [dict(r) for r in store.db["trials"].rows_where("sweep = ?", [sweep], order_by="lr, seed")]


def sweep_row(store: RunStore, sweep: str) -> dict[str, Any]:
    """A sweep's row, config and summary parsed; UserError naming the sweeps there are."""
    row = store.db.execute(
        "SELECT config, status, best_lr, summary FROM sweeps WHERE id = ?", [sweep]
    ).fetchone()
    if row is None:
        ids = [r[0] for r in store.db.execute("SELECT id FROM sweeps ORDER BY created")]
        raise UserError(f"no sweep {sweep!r}; allowed: {', '.join(ids) or 'none yet (run transfer sweep)'}")
    return {
        "id": sweep,
        "config": json.loads(row[0]),
        "status": row[1],
        "best_lr": row[2],
        "summary": json.loads(row[3] or "{}"),
    }


def set_summary(store: RunStore, sweep: str, summary: dict[str, Any]) -> None:
    with store.write() as db:
        db.execute("UPDATE sweeps SET summary = ? WHERE id = ?", [json.dumps(summary), sweep])


def finish_sweep(store: RunStore, sweep: str, best_lr: float, summary: dict[str, Any]) -> None:
    with store.write() as db:
        db.execute(
            "UPDATE sweeps SET status = 'finished', best_lr = ?, ended = ?, summary = ? WHERE id = ?",
            [best_lr, time.time(), json.dumps(summary), sweep],
        )


def fail_sweep(store: RunStore, sweep: str) -> None:
    with store.write() as db:
        db.execute("UPDATE sweeps SET status = 'failed' WHERE id = ?", [sweep])


def claim_finaliser(store: RunStore, sweep: str) -> bool:
    """Whether this process is (or now becomes) the one that finalises the sweep."""
    with store.write() as db:
        pid, host = db.execute(
            "SELECT finalizer, finalizer_host FROM sweeps WHERE id = ?", [sweep]
        ).fetchone()
        # Held while its process lives (a process on another host cannot be checked: assume it does).
        held = pid is not None and (host != socket.gethostname() or pid_alive(pid))
        if held:
            return bool(pid == os.getpid())
        db.execute(
            "UPDATE sweeps SET finalizer = ?, finalizer_host = ? WHERE id = ?",
            [os.getpid(), socket.gethostname(), sweep],
        )
    return True
