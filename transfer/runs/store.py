"""The run registry: one SQLite file (WAL) with `runs`, `metrics` and `checkpoints`.

Several processes (trainer, sweep trials, `transfer runs`) share one file, so every write is one
`BEGIN IMMEDIATE` transaction and every connection waits up to 30 s for the write lock. A process
killed at any moment leaves its run `running`; the next read of the registry marks it `crashed`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.metadata
import json
import os
import secrets
import socket
import sqlite3
import subprocess
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal, get_args

from sqlite_utils import Database
from sqlite_utils.migrations import Migrations

from transfer.config import stored_config
from transfer.errors import UserError, write_refused
from transfer.runs.folders import is_complete
from transfer.runs.folders import to_json as _json

Kind = Literal["pretrain", "adapt", "eval", "sweep-trial"]
Status = Literal["running", "finished", "crashed", "failed"]
BUSY_TIMEOUT_S = 30.0

migrations = Migrations("transfer.runs")


@migrations()
def create_tables(db: Database) -> None:
    # CHECK constraints keep a typo'd kind or status out of the file even if a caller skips Python.
    kinds, statuses = (", ".join(f"'{v}'" for v in get_args(t)) for t in (Kind, Status))
    db.execute(f"""CREATE TABLE runs (
        id TEXT PRIMARY KEY, kind TEXT NOT NULL CHECK (kind IN ({kinds})), parent TEXT REFERENCES runs(id),
        config TEXT NOT NULL, status TEXT NOT NULL CHECK (status IN ({statuses})), code_version TEXT NOT NULL,
        started REAL NOT NULL, ended REAL, seed INTEGER NOT NULL, pid INTEGER NOT NULL, host TEXT NOT NULL,
        summary TEXT, error TEXT)""")
    # value is nullable because SQLite stores NaN as NULL; reads turn NULL back into NaN.
    db.execute("""CREATE TABLE metrics (run TEXT NOT NULL REFERENCES runs(id), step INTEGER NOT NULL,
        name TEXT NOT NULL, value REAL, UNIQUE (run, step, name))""")
    db.execute("""CREATE TABLE checkpoints (run TEXT NOT NULL REFERENCES runs(id), step INTEGER NOT NULL,
        path TEXT NOT NULL, metrics TEXT NOT NULL, created REAL NOT NULL, UNIQUE (run, step))""")


@migrations()
def add_episodes_and_sweeps(db: Database) -> None:
    # One row per evaluated episode, keyed by its index in the split's fixed manifest, so tables
    # pair agents episode by episode and bootstrap over episodes.
    db.execute("""CREATE TABLE episodes (run TEXT NOT NULL REFERENCES runs(id), episode INTEGER NOT NULL,
        seed INTEGER NOT NULL, house INTEGER, goal TEXT NOT NULL, success INTEGER NOT NULL, length INTEGER NOT NULL,
        path_length REAL NOT NULL, shortest_path REAL NOT NULL, shortest_length INTEGER NOT NULL, invalid INTEGER NOT NULL,
        curvature REAL NOT NULL, spl REAL NOT NULL, sel REAL NOT NULL, positions TEXT NOT NULL, actions TEXT NOT NULL,
        UNIQUE (run, episode))""")
    db.execute("""CREATE TABLE sweeps (id TEXT PRIMARY KEY, key TEXT NOT NULL UNIQUE, config TEXT NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('running', 'finished', 'failed')), created REAL NOT NULL, ended REAL,
        best_lr REAL, summary TEXT, finalizer INTEGER, finalizer_host TEXT)""")
    db.execute("""CREATE TABLE trials (sweep TEXT NOT NULL REFERENCES sweeps(id), lr REAL NOT NULL, seed INTEGER NOT NULL,
        status TEXT NOT NULL CHECK (status IN ('pending', 'running', 'finished', 'crashed')), run TEXT REFERENCES runs(id),
        val_eval TEXT REFERENCES runs(id), test_eval TEXT REFERENCES runs(id), pid INTEGER, host TEXT, attempts INTEGER NOT NULL DEFAULT 0,
        started REAL, ended REAL, val_sr REAL, val_spl REAL, error TEXT, UNIQUE (sweep, lr, seed))""")


@migrations()
def add_parent_step(db: Database) -> None:
    # The checkpoint step of `parent` a `pretrain --branch` run began from: its earlier steps were
    # trained there (transfer.runs.refs.branch_lineage). NULL for other runs, and for branches
    # made before this column.
    db.execute("ALTER TABLE runs ADD COLUMN parent_step INTEGER")


@migrations()
def drop_inert_kickstart(db: Database) -> None:
    # Until 2026-12-18 kickstarting acted only after an imitation warm-up, and an adaptation kept
    # its source's ppo.kickstart_coef with the warm-up set to 0. Such runs trained by PPO alone;
    # now that ppo.kickstart_coef acts without a warm-up, their stored config says so, so that a
    # resume trains as they did and tables do not name a kickstart they never had.
    for run, text in db.execute("SELECT id, config FROM runs").fetchall():
        cfg = json.loads(text)
        ppo = cfg.get("ppo", {})
        if ppo.get("kickstart_coef", 0) and not ppo.get("imitation_steps", 0):
            ppo["kickstart_coef"] = 0.0
            db.execute("UPDATE runs SET config = ? WHERE id = ?", [_json(cfg), run])


@migrations()
def name_the_plain_value_loss(db: Database) -> None:
    # Until 2026-12-25 every run trained with the plain squared value error; ppo.value_clip (the
    # paper's clipped value loss) is the default since. Their stored configs say what they trained
    # with (transfer.config.legacy), so that a resume trains as they did and tables name it.
    for run, text in db.execute("SELECT id, config FROM runs").fetchall():
        cfg = json.loads(text)
        if (new := stored_config(cfg)) is not cfg:
            db.execute("UPDATE runs SET config = ? WHERE id = ?", [_json(new), run])


def _not_writable(path: Path, e: sqlite3.OperationalError) -> bool:
    """SQLite's words for a file or folder it may read but not write (WAL needs to write beside the file)."""
    text = str(e).lower()
    if "readonly" in text or "read-only" in text:
        return True
    return "unable to open" in text and (not os.access(path.parent, os.W_OK) or _read_only_fs(path.parent))


def _read_only_fs(folder: Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def unreadable_registry(path: Path | str, reason: object) -> UserError:
    """The one-line error for a --db that is not a readable registry (RunStore.open, and the CLI for damage found later)."""
    return UserError(
        f"--db {path} is not a readable run registry ({reason}); allowed: a registry file made by transfer, or a new file path"
    )


class RunNotFound(UserError):
    """A run id that is not in the registry."""


@functools.cache
def code_version() -> str:
    """`git describe --always --dirty` of this checkout, else the installed package version."""
    root = Path(__file__).resolve().parents[2]
    # Only ask git when this package sits at the top of a checkout: an installed copy inside some
    # other repository would otherwise report that repository's commit.
    if (root / ".git").exists():
        with contextlib.suppress(OSError, subprocess.SubprocessError):
            cmd = ["git", "describe", "--always", "--dirty"]
            return subprocess.run(
                cmd, cwd=root, capture_output=True, text=True, timeout=10, check=True
            ).stdout.strip()
    with contextlib.suppress(importlib.metadata.PackageNotFoundError):
        return importlib.metadata.version("transfer")
    return "unknown"


def pid_alive(pid: int) -> bool:
    """Whether a process with this id runs on this host (a reaped or zombie process does not)."""
    try:
        os.kill(pid, 0)  # signal 0: existence check only
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    # A killed child its parent has not reaped yet still answers signals but will never write again.
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return True


def _check_kind(kind: str) -> None:
    if kind not in get_args(Kind):
        raise UserError(f"unknown run kind {kind!r}; allowed: {', '.join(get_args(Kind))}")


def _parse_run(row: dict[str, Any]) -> dict[str, Any]:
    row["config"] = json.loads(row["config"])
    row["summary"] = None if row["summary"] is None else json.loads(row["summary"])
    return row


def _insert_run(db: Database, row: dict[str, Any]) -> str:
    """Insert `row` into runs under a fresh id (`r-<8 hex>`), inside the caller's write transaction."""
    while True:
        run = f"r-{secrets.token_hex(4)}"
        # OR IGNORE: an id already taken (one in 4 billion) inserts nothing, and we draw again.
        if db.execute(
            f"INSERT OR IGNORE INTO runs (id, {', '.join(row)}) VALUES (?{', ?' * len(row)})",
            [run, *row.values()],
        ).rowcount:
            return run


@dataclasses.dataclass
class RunStore:
    """Runs, their metrics and checkpoints, in one SQLite file shared by many processes."""

    db: Database
    name: str  # the file name, for error messages
    path: Path | None = None  # the file (None for ":memory:"): checkpoint folders live beside it

    @classmethod
    def open(cls, path: Path | str) -> RunStore:
        """Open (creating or migrating) the registry at `path`; `":memory:"` for a throwaway one.
        A path that is a folder, not SQLite, or a damaged registry is a UserError naming it."""
        memory = str(path) == ":memory:"
        if not memory and Path(path).is_dir():
            raise UserError(
                f"--db {path} is a folder; allowed: a registry file made by transfer, or a new file path"
            )
        try:
            return cls._open(path, memory)
        except OSError as e:  # its folder cannot be made (read-only file system, no permission)
            raise (write_refused(e, path, "the registry's folder cannot be made") or e) from None
        except sqlite3.OperationalError as e:
            if not memory and _not_writable(Path(path), e):
                raise UserError(
                    f"--db {path} is not writable ({e}); allowed: a registry path in a folder you can write"
                ) from None
            raise unreadable_registry(path, e) from None
        except (
            sqlite3.DatabaseError
        ) as e:  # "file is not a database", "database disk image is malformed", ...
            raise unreadable_registry(path, e) from None

    @classmethod
    def _open(cls, path: Path | str, memory: bool) -> RunStore:
        if not memory:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        db = Database(sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S))  # timeout= is SQLite's busy timeout
        try:
            db.execute("PRAGMA foreign_keys = ON")
            if not memory:
                db.enable_wal()
                # synchronous=NORMAL is durable across process crashes in WAL mode and avoids an fsync
                # per metric row; only a power cut can lose the last transactions.
                db.execute("PRAGMA synchronous = NORMAL")
            store = cls(db, "memory" if memory else Path(path).name, None if memory else Path(path).resolve())
            if migrations.pending(db):
                # Two processes opening a new file at once: the write lock makes the second one wait,
                # then apply() re-reads what is applied and finds nothing left to do.
                with store.write():
                    migrations.apply(db)
        except BaseException:
            db.close()  # closing also removes the -wal and -shm files it made beside a file it could not read
            raise
        return store

    def file(self) -> Path:
        """The registry's file, beside which its runs' checkpoints live; UserError for `:memory:`."""
        if self.path is None:
            raise UserError(
                "a run's checkpoints live beside its registry; allowed: a registry file, not :memory:"
            )
        return self.path

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextlib.contextmanager
    def write(self) -> Iterator[Database]:
        # Not db.atomic(): its deferred BEGIN reads the schema before writing, and in WAL mode a
        # concurrent commit then fails the write at once with SQLITE_BUSY instead of waiting.
        # IMMEDIATE takes the write lock up front and waits up to the busy timeout.
        self.db.conn.execute("BEGIN IMMEDIATE")
        try:
            yield self.db  # sqlite-utils calls inside nest as savepoints
        except BaseException:
            self.db.rollback()
            raise
        self.db.commit()

    def _missing(self, run: str) -> RunNotFound:
        return RunNotFound(f"no run {run!r} in {self.name}; see `transfer runs`")

    def _require(self, run: str) -> None:
        if not self.db.execute("SELECT 1 FROM runs WHERE id = ?", [run]).fetchone():
            raise self._missing(run)

    def create_run(
        self,
        kind: Kind,
        config: dict[str, Any],
        seed: int,
        parent: str | None = None,
        parent_step: int | None = None,
    ) -> str:
        """Register a `running` run owned by this process; returns its id (`r-<8 hex>`).
        `parent_step`: the parent's checkpoint it starts from (`pretrain --branch`)."""
        _check_kind(kind)
        if parent is not None:
            self._require(parent)
        elif parent_step is not None:
            raise ValueError("parent_step names a checkpoint of the parent: give the parent too")
        row = {
            "kind": kind,
            "parent": parent,
            "parent_step": parent_step,
            "config": _json(config),
            "status": "running",
            "code_version": code_version(),
            "started": time.time(),
            "seed": int(seed),
            "pid": os.getpid(),
            "host": socket.gethostname(),
        }
        with self.write() as db:
            return _insert_run(db, row)

    def import_pretrain(
        self,
        config: dict[str, Any],
        summary: dict[str, Any],
        step: int,
        copy: Callable[[str], Path],
        version: str,
        metrics: Sequence[tuple[int, str, float]] = (),
    ) -> str:
        """A finished pretrain run made elsewhere (a shipped agent), trained at code `version`, with
        the metric rows (step, name, value) it brought along: registered once per key
        `summary["imported"]` and found again after that. `copy(run)` puts its one checkpoint into
        the registry's own folder for the new run id, so the run keeps its weights whatever later
        happens to where they came from. Look-up, copy and inserts share one write transaction:
        two processes importing at once make one run."""
        key = summary["imported"]
        found = self.imported_run(key)
        if found:
            return found
        now = time.time()
        row = {
            "kind": "pretrain",
            "parent": None,
            "config": _json(config),
            "status": "finished",
            "code_version": version,
            "started": now,
            "ended": now,
            "seed": int(config["run"]["seed"]),
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "summary": _json(summary),
        }
        with self.write() as db:
            found = self.imported_run(key, db)
            if found:
                return found
            run = _insert_run(db, row)
            path = copy(run)
            db["checkpoints"].insert(
                {
                    "run": run,
                    "step": int(step),
                    "path": str(Path(path).resolve()),
                    "metrics": _json({}),
                    "created": now,
                },
                replace=True,
            )
            if metrics:
                db["metrics"].insert_all(
                    [{"run": run, "step": int(k), "name": n, "value": float(v)} for k, n, v in metrics],
                    replace=True,
                )
        return run

    def imported_run(self, key: str, db: Database | None = None) -> str | None:
        """The run a shipped agent was imported as (summary["imported"] == key), the oldest; `db`:
        the caller's write transaction."""
        # json_valid first: one summary holding a NaN (allowed in summaries) would fail json_extract.
        lookup = (
            "SELECT id FROM runs WHERE kind = 'pretrain' AND status = 'finished' "
            "AND CASE WHEN json_valid(summary) THEN json_extract(summary, '$.imported') END = ? ORDER BY started, id"
        )
        found = (db or self.db).execute(lookup, [key]).fetchone()
        return None if found is None else str(found[0])

    def _set(self, run: str, values: dict[str, Any], where: str = "") -> bool:
        sets = ", ".join(f"{k} = ?" for k in values)
        with self.write() as db:
            changed = db.execute(
                f"UPDATE runs SET {sets} WHERE id = ? {where}", [*values.values(), run]
            ).rowcount
        if not changed:
            self._require(run)
        return bool(changed)

    def finish(self, run: str, summary: dict[str, Any]) -> None:
        """Mark a run finished with its final metrics."""
        self._set(run, {"status": "finished", "ended": time.time(), "summary": _json(summary), "error": None})

    def fail(self, run: str, error: str) -> None:
        """Mark a run failed (an exception the process saw, unlike a crash it did not survive)."""
        self._set(run, {"status": "failed", "ended": time.time(), "error": error})

    def reopen(self, run: str) -> None:
        """Hand a crashed or failed run to this process again, to resume it."""
        self.mark_crashed()
        values = {
            "status": "running",
            "ended": None,
            "error": None,
            "pid": os.getpid(),
            "host": socket.gethostname(),
        }
        if not self._set(run, values, where="AND status IN ('crashed', 'failed')"):
            raise UserError(
                f"run {run!r} is {self.get(run)['status']}; only a crashed or failed run can be reopened"
            )

    def reap_dead(
        self,
        table: str,
        keys: tuple[str, ...],
        updates: dict[str, Any],
        where: str = "",
        params: tuple[Any, ...] = (),
    ) -> list[tuple]:
        """Rows of `table` (runs or trials) `running` in a process of this host that is gone get
        `updates`; returns their `keys`. The one dead-owner rule of the registry."""
        host = socket.gethostname()
        rows = self.db.execute(
            f"SELECT {', '.join(keys)}, pid FROM {table} WHERE status = 'running' AND host = ? {where}",
            [host, *params],
        ).fetchall()
        dead = [tuple(r) for r in rows if not pid_alive(r[-1])]
        if dead:
            sets = ", ".join(f"{k} = ?" for k in updates)
            match = " AND ".join(f"{k} = ?" for k in keys)
            with self.write() as db:
                for *key, pid in dead:
                    # pid in the WHERE: a row another process took over meanwhile is left alone.
                    db.execute(
                        f"UPDATE {table} SET {sets} WHERE {match} AND status = 'running' AND pid = ?",
                        [*updates.values(), *key, pid],
                    )
        return [r[:-1] for r in dead]

    def mark_crashed(self) -> list[str]:
        """Mark `crashed` every running run of this host whose process is gone; returns their ids."""
        return [
            run for (run,) in self.reap_dead("runs", ("id",), {"status": "crashed", "ended": time.time()})
        ]

    def get(self, run: str) -> dict[str, Any]:
        """One run, with config and summary parsed."""
        self.mark_crashed()
        rows = list(self.db["runs"].rows_where("id = ?", [run]))
        if not rows:
            raise self._missing(run)
        return _parse_run(rows[0])

    def list_runs(self, kind: str | None = None) -> list[dict[str, Any]]:
        """All runs (of one kind), oldest first."""
        if kind is not None:
            _check_kind(kind)
        self.mark_crashed()
        where, args = ("kind = ?", [kind]) if kind else (None, [])
        return [_parse_run(r) for r in self.db["runs"].rows_where(where, args, order_by="started, id")]

    def log_metrics(self, run: str, step: int, values: dict[str, float]) -> None:
        """Write one step's metrics in one transaction; a re-logged (run, step, name) overwrites."""
        self._require(run)  # a clear error; the foreign key would only say "constraint failed"
        rows = [
            {"run": run, "step": int(step), "name": name, "value": float(v)} for name, v in values.items()
        ]
        with self.write() as db:
            db["metrics"].insert_all(rows, replace=True)

    def metrics(self, run: str, name: str | None = None) -> list[dict[str, Any]]:
        """Metric rows of a run (one name, or all), ordered by step."""
        self._require(run)
        where, args = ("run = ? AND name = ?", [run, name]) if name else ("run = ?", [run])
        rows = self.db["metrics"].rows_where(where, args, order_by="step, name")
        return [{**r, "value": float("nan") if r["value"] is None else r["value"]} for r in rows]

    def first_logged_step(self, run: str) -> int | None:
        """The lowest step any metric of `run` was logged at (None: none logged)."""
        self._require(run)
        row = self.db.execute("SELECT MIN(step) FROM metrics WHERE run = ?", [run]).fetchone()
        return None if row[0] is None else int(row[0])

    def add_checkpoint(self, run: str, step: int, path: Path | str, metrics: dict[str, float]) -> None:
        """Record a saved checkpoint folder; saving the same step again replaces the row."""
        self._require(run)
        row = {
            "run": run,
            "step": int(step),
            "path": str(Path(path).resolve()),
            "metrics": _json(metrics),
            "created": time.time(),
        }
        with self.write() as db:
            db["checkpoints"].insert(row, replace=True)

    def checkpoints(self, run: str) -> list[dict[str, Any]]:
        """Checkpoint rows of a run, ordered by step, metrics parsed."""
        self._require(run)
        rows = self.db["checkpoints"].rows_where("run = ?", [run], order_by="step")
        return [{**r, "metrics": json.loads(r["metrics"])} for r in rows]

    def drop_checkpoint(self, run: str, step: int) -> None:
        """Forget a checkpoint row (transfer.runs.retention deletes its folder after)."""
        with self.write() as db:
            db.execute("DELETE FROM checkpoints WHERE run = ? AND step = ?", [run, int(step)])

    def named_checkpoints(self, run: str) -> set[int] | None:
        """Steps of `run` that other rows name (an eval run's checkpoint, an adaptation's source, a branch's
        start); None when a sweep trial trains `run` (its curve evaluates every checkpoint)."""
        if self.db.execute("SELECT 1 FROM trials WHERE run = ? LIMIT 1", [run]).fetchone():
            return None
        steps: set[int] = set()
        for text, parent, parent_step in self.db.execute(
            "SELECT config, parent, parent_step FROM runs WHERE id != ?", [run]
        ).fetchall():
            if parent == run and parent_step is not None:
                steps.add(int(parent_step))
            cfg = json.loads(text)
            if cfg.get("run") == run and "checkpoint" in cfg:  # an eval run
                steps.add(int(cfg["checkpoint"]))
            adapt = cfg.get("adapt") or {}
            if adapt.get("source") == run:
                steps.add(int(adapt["checkpoint"]))
        return steps

    def add_episodes(self, run: str, rows: list[dict[str, Any]]) -> None:
        """Per-episode results of an eval run, in one transaction."""
        self._require(run)
        with self.write() as db:
            db["episodes"].insert_all([{"run": run, **r} for r in rows], replace=True)

    def episodes(self, run: str) -> list[dict[str, Any]]:
        """An eval run's episodes, by manifest index, positions and actions parsed."""
        self._require(run)
        rows = self.db["episodes"].rows_where("run = ?", [run], order_by="episode")
        return [
            {
                **r,
                "success": bool(r["success"]),
                "positions": json.loads(r["positions"]),
                "actions": json.loads(r["actions"]),
            }
            for r in rows
        ]

    def latest_checkpoint(self, run: str) -> dict[str, Any] | None:
        """The newest checkpoint whose folder exists and whose hashes verify, else None."""
        return next((r for r in reversed(self.checkpoints(run)) if is_complete(Path(r["path"]))), None)
