"""Progress without a terminal (transfer.report.progress.Lines): a line every N seconds with rate and
ETA, the last one when a task completes, none when the command fails (its error stays one line)."""

from __future__ import annotations

import io

import pytest
from rich.console import Console

from transfer.report.progress import Lines, clock, eta, progress


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _lines(every_s: float = 30.0) -> tuple[Lines, io.StringIO, Clock]:
    buf = io.StringIO()
    bar = Lines(Console(file=buf, width=200), every_s)
    bar.clock = Clock()
    return bar, buf, bar.clock


def test_a_line_every_n_seconds_with_rate_and_eta_and_one_at_the_end() -> None:
    bar, buf, now = _lines()
    with bar:
        task = bar.add_task("train", total=1000, info="")
        now.now = 10.0
        bar.update(task, completed=100, info="300 steps/s")
        assert buf.getvalue() == ""  # not yet 30 s
        now.now = 30.0
        bar.update(task, completed=250)
        assert buf.getvalue().splitlines() == [
            "train 250/1,000 (25%), 8.3/s, elapsed 30s, ETA 1m30s, 300 steps/s"
        ]
        now.now = 40.0
        bar.update(task, completed=1000)
    assert (
        buf.getvalue().splitlines()[-1]
        == "train 1,000/1,000 (100%), 25.0/s, elapsed 40s, ETA 0s, 300 steps/s"
    )
    assert len(buf.getvalue().splitlines()) == 2


def test_a_failed_or_unfinished_task_prints_no_last_line() -> None:
    bar, buf, now = _lines()
    with pytest.raises(RuntimeError), bar:
        task = bar.add_task("eval episodes", total=5)
        bar.advance(task)
        raise RuntimeError("boom")
    bar2, buf2, _ = _lines()
    with bar2:
        bar2.advance(bar2.add_task("eval episodes", total=5), 3)
    assert buf.getvalue() == "" and buf2.getvalue() == ""


def test_a_slow_task_counts_by_the_minute() -> None:
    bar, _, now = _lines()
    task = bar.add_task("sweep trials", total=4)
    now.now = 120.0
    bar.update(task, completed=1)
    assert bar.line(task) == "sweep trials 1/4 (25%), 0.5/min, elapsed 2m00s, ETA 6m00s"


def test_a_resumed_run_counts_its_rate_and_eta_from_where_it_resumed() -> None:
    # 100,000 of 300,000 steps done before the resume, 6,000 more in this process's first 30 s:
    # 200/s and 16m10s left, not 3,533/s from the run's first step
    bar, _, now = _lines()
    task = bar.add_task("train", total=300_000, completed=100_000)
    now.now = 30.0
    bar.update(task, completed=106_000)
    assert bar.line(task) == "train 106,000/300,000 (35%), 200.0/s, elapsed 30s, ETA 16m10s"


def test_eta_and_clock_read_as_people_read_them() -> None:
    assert eta(0, 10, 5.0) is None and eta(5, 10, 5.0) == 5.0 and eta(10, 10, 3.0) == 0.0
    assert [clock(s) for s in (0, 12.4, 65, 3725)] == ["0s", "12s", "1m05s", "1h02m"]


def test_a_terminal_gets_a_bar_and_a_log_or_ci_gets_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = Console(file=io.StringIO(), force_terminal=True)
    monkeypatch.delenv("CI", raising=False)
    assert not isinstance(progress(terminal), Lines)
    assert isinstance(progress(Console(file=io.StringIO())), Lines)
    monkeypatch.setenv("CI", "true")
    monkeypatch.setenv("TRANSFER_PROGRESS_EVERY_S", "5")
    ci = progress(terminal)
    assert isinstance(ci, Lines) and ci.every_s == 5.0
