"""Progress that tells the time: a bar with rate and ETA on a terminal, a line every few seconds
elsewhere (a log file, CI), so a long command never runs silent and never floods a log.

Both take the calls the CLI makes of rich's `Progress`: add_task, update, advance, and use as a
context manager. Only what the CLI shows lives here; the numbers come from the jobs' callbacks.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

# Seconds between two lines without a terminal (TRANSFER_PROGRESS_EVERY_S overrides it; 0: every update).
EVERY_S = 30.0


def clock(seconds: float) -> str:
    """`1h02m`, `4m05s`, `12s`: an ETA or an elapsed time, as people read them."""
    s = max(0, round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def eta(done: float, total: float, elapsed: float) -> float | None:
    """Seconds left at the rate so far; None before anything is done."""
    if done <= 0 or elapsed <= 0:
        return None
    return max(0.0, (total - done) * elapsed / done)


class Lines:
    """rich's Progress calls, printed as one line per task every `every_s` seconds and at the end."""

    def __init__(self, console: Console, every_s: float, enabled: bool = True) -> None:
        self.console, self.every_s, self.enabled = console, every_s, enabled
        self.tasks: dict[int, dict[str, Any]] = {}
        self.clock: Callable[[], float] = time.monotonic

    def add_task(
        self, description: str, total: float | None = None, completed: float = 0, **fields: Any
    ) -> int:
        """As rich's: `completed` is done before this process began (a resumed run's steps), so
        the rate and the ETA count from there."""
        now = self.clock()
        task = len(self.tasks)
        self.tasks[task] = {
            "name": description,
            "total": total or 0,
            "done": float(completed),
            "base": float(completed),
            "start": now,
            "said": now,
            **fields,
        }
        return task

    def update(self, task: int, completed: float | None = None, total: float | None = None,
               advance: float | None = None, **fields: Any) -> None:  # fmt: skip
        t = self.tasks[task]
        if total is not None:
            t["total"] = total
        if completed is not None:
            t["done"] = completed
        if advance is not None:
            t["done"] += advance
        t.update(fields)
        if self.clock() - t["said"] >= self.every_s:
            self._say(task)

    def advance(self, task: int, advance: float = 1) -> None:
        self.update(task, advance=advance)

    def line(self, task: int) -> str:
        t = self.tasks[task]
        elapsed = self.clock() - t["start"]
        left = eta(t["done"] - t["base"], t["total"] - t["base"], elapsed)
        rate = (t["done"] - t["base"]) / elapsed if elapsed > 0 else 0.0
        parts = [f"{t['name']} {t['done']:,.0f}/{t['total']:,.0f}"]
        if t["total"]:
            parts[0] += f" ({100 * t['done'] / t['total']:.0f}%)"
        # trials come by the minute
        pace = f"{rate:,.1f}/s" if rate >= 1 or rate == 0 else f"{rate * 60:,.1f}/min"
        parts += [
            pace,
            f"elapsed {clock(elapsed)}",
            f"ETA {clock(left) if left is not None else '?'}",
        ]
        if t.get("info"):
            parts.append(str(t["info"]))
        return ", ".join(parts)

    def _say(self, task: int) -> None:
        self.tasks[task]["said"] = self.clock()
        if self.enabled:
            self.console.print(self.line(task), markup=False, highlight=False, soft_wrap=True)

    def __enter__(self) -> Lines:
        return self

    def __exit__(self, kind: object, *exc: object) -> None:
        # The last line of a task that ran to its end; a command that failed says why instead, in one line.
        for task, t in self.tasks.items():
            if kind is None and t["total"] and t["done"] >= t["total"]:
                self._say(task)


def progress(console: Console, enabled: bool = True, info: bool = False) -> Progress | Lines:
    """A bar with rate and ETA on a terminal; `Lines` without one, or under CI=true."""
    every = float(os.environ.get("TRANSFER_PROGRESS_EVERY_S", EVERY_S))
    if not console.is_terminal or os.environ.get("CI", "").lower() in ("1", "true"):
        return Lines(console, every, enabled)
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        *([TextColumn("{task.fields[info]}")] if info else []),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    ]
    return Progress(*columns, console=console, transient=False, disable=not enabled)
