"""Faults found trying the tool as a new user would (issue 15, point 7): a --db that is a folder,
not SQLite, or a truncated registry is one line and exit 2 in every command that opens one; and
`latest` never falls back silently past a newest checkpoint that fails its sha256 check."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from transfer.config import load_config
from transfer.errors import UserError
from transfer.jobs.evaluation import load_run_policy
from transfer.learn.policy import build_policy
from transfer.runs.checkpoints import save_checkpoint
from transfer.runs.store import RunStore

runner = CliRunner()

# Every command that opens a registry, with the least it needs besides --db.
COMMANDS = {
    "runs": ["runs"],
    "eval": ["eval", "--run", "r-00000000"],
    "resume": ["resume", "r-00000000"],
    "adapt": ["adapt", "--from", "r-00000000"],
    "sweep": ["sweep", "--from", "r-00000000"],
    "export": ["export", "--runs", "r-00000000"],
    "plot": ["plot", "--sweep", "s-00000000"],
    "curve": ["curve", "--runs", "r-00000000"],
}


def _bad(kind: str, tmp_path: Path) -> Path:
    if kind == "folder":
        (tmp_path / "db").mkdir()
        return tmp_path / "db"
    if kind == "not sqlite":
        (tmp_path / "notes.db").write_text("these are my notes, not a registry\n" * 20)
        return tmp_path / "notes.db"
    good = tmp_path / "good.db"
    store = RunStore.open(good)
    for i in range(200):
        store.create_run("eval", {"i": i, "pad": "x" * 500}, 0)
    store.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    store.close()
    data = good.read_bytes()
    (tmp_path / "cut.db").write_bytes(data[: len(data) // 3])  # a copy cut short
    return tmp_path / "cut.db"


@pytest.mark.parametrize("kind", ["folder", "not sqlite", "truncated"])
@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_bad_registry_is_one_line_and_exit_2_in_every_command(
    command: str, kind: str, tmp_path: Path
) -> None:
    db = _bad(kind, tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    result = runner.invoke(app, [*COMMANDS[command], "--db", str(db)])
    assert result.exit_code == 2, (result.output, result.exception)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(db) in lines[0], result.stderr
    assert "allowed:" in lines[0] and "Traceback" not in result.output
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written beside it


def _finished_run_at_64_and_128(tmp_path: Path) -> tuple[RunStore, str]:
    """A finished smoke pretrain in tmp_path/runs.db with checkpoints at steps 64 and 128."""
    cfg = load_config("smoke")
    policy = build_policy(cfg)
    store = RunStore.open(tmp_path / "runs.db")
    run = store.create_run("pretrain", cfg.model_dump(mode="json"), 0)
    for step in (64, 128):
        store.add_checkpoint(
            run,
            step,
            save_checkpoint(tmp_path / "ck", step, policy.state_dict(), {}, cfg.model_dump(mode="json"), {}),
            {},
        )
    store.finish(run, {"steps": 128})
    return store, run


def test_latest_refuses_to_fall_back_past_a_corrupt_newest_checkpoint(tmp_path: Path) -> None:
    store, run = _finished_run_at_64_and_128(tmp_path)
    newest = Path(store.checkpoints(run)[-1]["path"])
    (newest / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(
        UserError,
        match=r"newest checkpoint \(step 128\) .* fails its sha256 check; the newest complete one is step 64",
    ):
        load_run_policy(store, run, "latest")
    assert load_run_policy(store, run, "64")[2] == 64  # asked for by step, the older one is used
    result = runner.invoke(app, ["eval", "--run", run, "--episodes", "1", "--db", str(tmp_path / "runs.db")])
    assert result.exit_code == 2 and "step 128" in result.stderr and "step 64" in result.stderr
    result = runner.invoke(
        app, ["adapt", "--from", run, "--preset", "smoke", "--db", str(tmp_path / "runs.db")]
    )
    assert result.exit_code == 2 and "step 128" in result.stderr, result.stderr
    shutil.rmtree(newest)  # a newest folder that is gone entirely: the same refusal
    with pytest.raises(UserError, match="step 128"):
        load_run_policy(store, run, "latest")


def test_eval_takes_run_colon_step_as_adapt_does_and_refuses_two_steps(tmp_path: Path) -> None:
    _, run = _finished_run_at_64_and_128(tmp_path)
    db = tmp_path / "runs.db"
    result = runner.invoke(app, ["eval", "--run", f"{run}:64", "--episodes", "1", "--json", "--db", str(db)])
    assert result.exit_code == 0, result.output
    (ev,) = RunStore.open(db).list_runs("eval")
    assert ev["parent"] == run and ev["config"]["checkpoint"] == 64  # the step named, not the latest
    both = runner.invoke(
        app, ["eval", "--run", f"{run}:64", "--checkpoint", "128", "--episodes", "1", "--db", str(db)]
    )
    assert (
        both.exit_code == 2
        and both.stderr.strip() == f"error: --run {run}:64 and --checkpoint 128 name two steps; give one"
    )
    assert len(RunStore.open(db).list_runs("eval")) == 1  # nothing written
