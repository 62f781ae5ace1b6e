"""The exceptions the CLI turns into exit codes: UserError (one line, exit 2), RunInterrupted
(Ctrl-C during a training run, one line, exit 130) and RanksFailed (a multi-rank launch that
lost a rank, exit 1). All torch-free, so the CLI can catch them without importing the launcher."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


class UserError(ValueError):
    """Bad input from a user: the message names the problem and the allowed values."""


def capped(values: Sequence[object], head: int = 3, tail: int = 3) -> str:
    """An allowed-values list a person can read: all of a short one; else the first and last few and the count."""
    items = [str(v) for v in values]
    if len(items) <= head + tail + 1:
        return ", ".join(items)
    return f"{', '.join(items[:head])}, ..., {', '.join(items[-tail:])} ({len(items)} in all)"


class WriteRefused(UserError):
    """The disk refused a write (no space, no permission, a read-only file system): one line naming the path, exit 2."""


# The errnos that mean "this place cannot take the write", not a bug: the user frees space or picks another path.
REFUSED_WRITES = {
    28: "no space left on the device",
    122: "disk quota exceeded",
    13: "permission denied",
    1: "operation not permitted",
    30: "read-only file system",
}


def write_refused(e: OSError, path: object, needs: str = "") -> WriteRefused | None:
    """The one-line error for an OSError that is a refused write (None for any other OSError)."""
    why = REFUSED_WRITES.get(e.errno or 0)
    if why is None:
        return None
    return WriteRefused(
        f"cannot write {path}: {why}{'; ' + needs if needs else ''}; allowed: a path on a device with room that you can write"
    )


class EvalIncomplete(UserError):
    """An evaluation stopped by an error in one episode: the episodes before it are kept (`records`,
    `summary`) and reported, and the message names the episode that failed."""

    def __init__(self, index: int, seed: int, reason: str, records: list, summary: dict | None) -> None:
        self.index, self.seed, self.records, self.summary = index, seed, records, summary
        done = f"SR {summary['success_rate']:.3f}, SPL {summary['spl']:.3f}" if summary else "none finished"
        super().__init__(
            f"episode {index} (seed {seed}) failed: {reason}; the {index} episodes before it are kept ({done})"
        )


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a training run: it is marked failed, and resumes from its newest complete checkpoint."""

    def __init__(self, run: str, step: int, checkpoint: int | None, db: object) -> None:
        self.run, self.step, self.checkpoint, self.db = run, step, checkpoint, db
        where = (
            f"from its checkpoint at step {checkpoint}"
            if checkpoint is not None
            else "from the start (no checkpoint yet)"
        )
        super().__init__(
            f"interrupted: run {run} at step {step}; `transfer resume {run} --db {db}` continues it {where}"
        )


@dataclass(frozen=True)
class RankFailure:
    rank: int
    pid: int
    exitcode: int  # negative: killed by that signal
    signal: str | None


class RanksFailed(RuntimeError):
    """One or more ranks exited non-zero; the agent has stopped the rest."""

    def __init__(self, failures: list[RankFailure]) -> None:
        self.failures = failures
        super().__init__(", ".join(describe(f) for f in failures))

    @property
    def user_error(self) -> bool:
        """Every rank stopped on a usage error (exit 2), which rank 0 has already printed."""
        return all(f.exitcode == 2 for f in self.failures)


def describe(f: RankFailure) -> str:
    how = f"signal {f.signal}" if f.signal else f"exit code {f.exitcode}"
    return f"rank {f.rank} (pid {f.pid}) ended with {how}"
