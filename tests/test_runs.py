"""The run registry and checkpoints, on real SQLite files and real folders in tmp_path."""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from transfer.errors import UserError
from transfer.runs.checkpoints import load_checkpoint, save_checkpoint
from transfer.runs.folders import CheckpointError, is_complete
from transfer.runs.store import RunNotFound, RunStore

ROOT = Path(__file__).resolve().parents[1]

# A process that registers a run and then hangs until it is killed.
HANG = """
import sys, time
from transfer.runs.store import RunStore
print(RunStore.open(sys.argv[1]).create_run("pretrain", {}, seed=0), flush=True)
time.sleep(600)
"""

# A process that waits for a go file, opens the (maybe new) registry, and logs one row per step.
WRITER = """
import sys, time
from pathlib import Path
from transfer.runs.store import RunStore
db, go, worker = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
while not go.exists():
    time.sleep(0.005)
store = RunStore.open(db)
run = store.create_run("sweep-trial", {"worker": worker}, seed=worker)
for step in range(200):
    store.log_metrics(run, step, {"train/x": step * 10 + worker})
print(run, flush=True)
"""


@pytest.fixture
def store(tmp_path: Path) -> Iterator[RunStore]:
    s = RunStore.open(tmp_path / "runs.db")
    yield s
    s.close()


def _spawn(script: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", script, *args], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )


def _raw(path: Path) -> sqlite3.Connection:
    """A plain sqlite3 connection: asserts read the file, not the store's view of it."""
    return sqlite3.connect(path)


# --- registry --------------------------------------------------------------------------------


def test_create_log_finish_round_trip(tmp_path: Path, store: RunStore) -> None:
    run = store.create_run("pretrain", {"ppo": {"lr": 3e-4}, "weights": Path("/w.pt")}, seed=7)
    assert run.startswith("r-") and len(run) == 10 and int(run[2:], 16) >= 0
    store.log_metrics(run, 1, {"train/loss": 0.5, "train/reward": 1.0})
    store.log_metrics(run, 2, {"train/loss": 0.25, "train/nan": float("nan")})
    store.finish(run, {"eval/sr": 0.4})
    store.close()

    again = RunStore.open(tmp_path / "runs.db")  # a new connection sees what the first committed
    row = again.get(run)
    assert row["status"] == "finished" and row["kind"] == "pretrain" and row["seed"] == 7
    assert row["config"] == {"ppo": {"lr": 3e-4}, "weights": "/w.pt"}
    assert row["summary"] == {"eval/sr": 0.4}
    assert row["pid"] == os.getpid() and row["host"] and row["code_version"]
    assert row["ended"] >= row["started"] > 0
    assert [(m["step"], m["value"]) for m in again.metrics(run, "train/loss")] == [(1, 0.5), (2, 0.25)]
    assert math.isnan(again.metrics(run, "train/nan")[0]["value"])
    assert len(again.metrics(run)) == 4
    assert [r["id"] for r in again.list_runs("pretrain")] == [run]
    assert again.list_runs("adapt") == []
    again.close()
    assert _raw(tmp_path / "runs.db").execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_in_memory_store() -> None:
    s = RunStore.open(":memory:")
    run = s.create_run("eval", {}, seed=0)
    s.log_metrics(run, 0, {"eval/sr": 1.0})
    assert s.metrics(run)[0]["value"] == 1.0


def test_schema_is_created_once_and_enforced(tmp_path: Path, store: RunStore) -> None:
    RunStore.open(tmp_path / "runs.db").close()  # opening again must not re-run or fail the migration
    con = _raw(tmp_path / "runs.db")
    tables = {"runs", "metrics", "checkpoints", "episodes", "sweeps", "trials"}
    assert tables <= {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    # one row per migration (tables, episodes and sweeps, parent_step, inert kickstart), each applied once
    assert con.execute("SELECT count(*) FROM _sqlite_migrations").fetchone()[0] == 5
    assert "parent_step" in {r[1] for r in con.execute("PRAGMA table_info(runs)")}
    run = store.create_run("adapt", {}, seed=0)
    con.execute("INSERT INTO metrics VALUES (?, 1, 'a', 1.0)", [run])
    with pytest.raises(sqlite3.IntegrityError):  # the UNIQUE constraint lives in the file
        con.execute("INSERT INTO metrics VALUES (?, 1, 'a', 2.0)", [run])
    with pytest.raises(sqlite3.IntegrityError):  # so does the CHECK on kind
        con.execute(
            "INSERT INTO runs (id, kind, config, status, code_version, started, seed, pid, host) VALUES ('r-x', 'pretrian', '{}', 'running', 'v', 0, 0, 1, 'h')"
        )


def test_relogged_metric_overwrites_instead_of_duplicating(tmp_path: Path, store: RunStore) -> None:
    run = store.create_run("pretrain", {}, seed=0)
    store.log_metrics(run, 5, {"train/loss": 1.0, "train/other": 3.0})
    store.log_metrics(run, 5, {"train/loss": 2.0})  # a resumed run re-logging step 5
    rows = _raw(tmp_path / "runs.db").execute(
        "SELECT value FROM metrics WHERE run = ? AND step = 5 AND name = 'train/loss'", [run]
    )
    assert rows.fetchall() == [(2.0,)]
    assert [m["value"] for m in store.metrics(run)] == [2.0, 3.0]


def test_unknown_run_and_kind_are_one_line_errors(store: RunStore) -> None:
    for call in (
        lambda: store.get("r-nope"),
        lambda: store.log_metrics("r-nope", 0, {"a": 1.0}),
        lambda: store.finish("r-nope", {}),
        lambda: store.checkpoints("r-nope"),
        lambda: store.create_run("adapt", {}, seed=0, parent="r-nope"),
    ):
        with pytest.raises(RunNotFound, match="no run 'r-nope' in runs.db") as e:
            call()
        assert isinstance(e.value, ValueError) and "\n" not in str(e.value)
    with pytest.raises(UserError, match="allowed: pretrain, adapt, eval, sweep-trial"):
        store.create_run("pretrian", {}, seed=0)  # type: ignore[arg-type]
    with pytest.raises(UserError, match="allowed"):
        store.list_runs("pretrian")  # type: ignore[arg-type]


def test_fail_then_reopen_for_resume(store: RunStore) -> None:
    parent = store.create_run("pretrain", {}, seed=0)
    run = store.create_run("adapt", {}, seed=1, parent=parent)
    store.fail(run, "ValueError: boom")
    row = store.get(run)
    assert (row["status"], row["error"], row["parent"]) == ("failed", "ValueError: boom", parent) and row[
        "ended"
    ]
    store.reopen(run)
    row = store.get(run)
    assert (row["status"], row["error"], row["ended"], row["pid"]) == ("running", None, None, os.getpid())
    store.finish(run, {})
    with pytest.raises(UserError, match="is finished; only a crashed or failed run"):
        store.reopen(run)


def test_killed_process_is_marked_crashed(tmp_path: Path, store: RunStore) -> None:
    mine = store.create_run("pretrain", {}, seed=0)  # this process is alive: stays running
    proc = _spawn(HANG, str(tmp_path / "runs.db"))
    try:
        run = proc.stdout.readline().strip()
        assert store.get(run)["status"] == "running"  # alive: not marked
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
        proc.wait()
    rows = {r["id"]: r for r in store.list_runs()}
    assert rows[run]["status"] == "crashed" and rows[run]["ended"] >= rows[run]["started"]
    assert rows[mine]["status"] == "running"
    store.reopen(run)  # the resume path
    assert store.get(run)["status"] == "running" and store.get(run)["pid"] == os.getpid()


def test_unreaped_killed_child_counts_as_crashed(tmp_path: Path, store: RunStore) -> None:
    proc = _spawn(HANG, str(tmp_path / "runs.db"))
    try:
        run = proc.stdout.readline().strip()
        os.kill(proc.pid, signal.SIGKILL)  # no wait(): the child stays a zombie, which answers kill(pid, 0)
        deadline = time.monotonic() + 10
        while Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert store.mark_crashed() == [run]
        assert store.get(run)["status"] == "crashed"
    finally:
        proc.kill()
        proc.wait()


def test_runs_of_other_hosts_are_left_alone(tmp_path: Path, store: RunStore) -> None:
    run = store.create_run("pretrain", {}, seed=0)
    with _raw(tmp_path / "runs.db") as con:  # a dead pid, but on a host whose processes we cannot see
        con.execute("UPDATE runs SET host = 'elsewhere', pid = 2147483646 WHERE id = ?", [run])
    assert store.get(run)["status"] == "running"


def test_concurrent_writers_lose_and_corrupt_nothing(tmp_path: Path) -> None:
    db, go = tmp_path / "runs.db", tmp_path / "go"
    procs = [_spawn(WRITER, str(db), str(go), str(w)) for w in (0, 1)]
    go.touch()  # both open the new file, migrate and write at the same moment
    outs = [p.communicate(timeout=120)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    con = _raw(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert con.execute("SELECT count(*) FROM metrics").fetchone()[0] == 400
    # each migration applied once
    assert con.execute("SELECT count(*) FROM _sqlite_migrations").fetchone()[0] == 5
    store = RunStore.open(db)
    for worker, run in enumerate(outs):
        assert [(m["step"], m["value"]) for m in store.metrics(run)] == [
            (s, s * 10 + worker) for s in range(200)
        ]
        assert store.get(run)["config"] == {"worker": worker}
    store.close()


# --- checkpoints -----------------------------------------------------------------------------


def _model_and_adam() -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    model(torch.randn(5, 4)).pow(2).sum().backward()
    opt.step()
    return model, opt


def _step(model: torch.nn.Module, opt: torch.optim.Optimizer) -> None:
    opt.zero_grad()
    model(torch.ones(3, 4)).pow(2).sum().backward()
    opt.step()


def _rehash(folder: Path, name: str) -> None:
    """Rewrite meta.json to match a replaced file: an attacker who edits both passes the hash check."""
    meta = json.loads((folder / "meta.json").read_text())
    meta["sha256"][name] = hashlib.sha256((folder / name).read_bytes()).hexdigest()
    (folder / "meta.json").write_text(json.dumps(meta))


def _save(dir: Path, step: int, value: float = 0.0) -> Path:
    return save_checkpoint(
        dir, step, {"w": torch.full((3,), value)}, {"state": {}, "param_groups": []}, {"k": 1}, {}
    )


class _Payload:
    """Unpickling this creates a file: the side effect a weights-only loader must never run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str, str]]:
        return (open, (str(self.marker), "w"))


def test_checkpoint_round_trip_restores_adam(tmp_path: Path) -> None:
    model, opt = _model_and_adam()
    path = save_checkpoint(
        tmp_path / "ckpt",
        42,
        model.state_dict(),
        opt.state_dict(),
        {"ppo": {"lr": 1e-2}, "w": Path("/x")},
        {"env_steps": 1234},
    )
    assert path == tmp_path / "ckpt" / "step-000000000042"
    assert sorted(p.name for p in path.iterdir()) == [
        "config.json",
        "meta.json",
        "model.safetensors",
        "optimizer.pt",
    ]
    assert is_complete(path)
    ckpt = load_checkpoint(path)
    assert (ckpt.step, ckpt.config, ckpt.extra) == (42, {"ppo": {"lr": 1e-2}, "w": "/x"}, {"env_steps": 1234})
    assert ckpt.model_state.keys() == model.state_dict().keys()
    assert all(torch.equal(ckpt.model_state[k], v) for k, v in model.state_dict().items())
    saved, loaded = opt.state_dict(), ckpt.optimizer_state
    assert loaded["param_groups"] == saved["param_groups"]
    for i, state in saved["state"].items():
        assert state.keys() == loaded["state"][i].keys() and all(
            torch.equal(loaded["state"][i][k], v) for k, v in state.items()
        )

    # Behaviour: the restored pair takes the same next step as the original (Adam's moments came back).
    model2, _ = _model_and_adam()
    torch.nn.init.zeros_(model2[0].weight)
    model2.load_state_dict(ckpt.model_state)
    opt2 = torch.optim.Adam(model2.parameters(), lr=1e-2)
    opt2.load_state_dict(ckpt.optimizer_state)
    _step(model, opt)
    _step(model2, opt2)
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), model2.parameters()))


def test_tied_and_non_contiguous_tensors_are_saved(tmp_path: Path) -> None:
    big = torch.arange(12.0).reshape(3, 4)
    state = {"w": big, "tied": big, "column": big[:, 1], "row": big[0]}
    ckpt = load_checkpoint(save_checkpoint(tmp_path, 1, state, {}, {}, {}))
    assert all(torch.equal(ckpt.model_state[k], v) for k, v in state.items())


@pytest.mark.parametrize("name", ["model.safetensors", "optimizer.pt", "config.json", "meta.json"])
def test_missing_file_is_named(tmp_path: Path, name: str) -> None:
    path = _save(tmp_path, 1)
    (path / name).unlink()
    with pytest.raises(CheckpointError, match=name.replace(".", r"\.")):
        load_checkpoint(path)
    assert not is_complete(path)


def test_tampered_weights_are_refused(tmp_path: Path) -> None:
    path = _save(tmp_path, 1, value=1.0)
    data = bytearray((path / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF  # one bit pattern inside the tensor bytes: still a valid safetensors file
    (path / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"model\.safetensors does not match its sha256"):
        load_checkpoint(path)
    assert not is_complete(path)


def test_non_safetensors_weights_are_refused_even_with_a_matching_hash(tmp_path: Path) -> None:
    path = _save(tmp_path, 1)
    (path / "model.safetensors").write_bytes(b"this is not a safetensors file at all")
    _rehash(path, "model.safetensors")
    with pytest.raises(CheckpointError, match=r"model\.safetensors is not a safetensors file"):
        load_checkpoint(path)


def test_pickled_object_in_optimizer_is_refused_and_never_run(tmp_path: Path) -> None:
    # Control: the payload really does create its file when loaded without weights_only.
    control = tmp_path / "control"
    buf = io.BytesIO()
    torch.save({"state": _Payload(control)}, buf)
    torch.load(io.BytesIO(buf.getvalue()), weights_only=False)
    assert control.exists()

    path, marker = _save(tmp_path / "ckpt", 1), tmp_path / "marker"
    torch.save({"state": _Payload(marker)}, path / "optimizer.pt")
    with pytest.raises(CheckpointError, match=r"optimizer\.pt does not match its sha256"):
        load_checkpoint(path)
    _rehash(path, "optimizer.pt")  # now only weights_only stands between the file and the payload
    with pytest.raises(
        CheckpointError, match=r"optimizer\.pt is not a plain tensor pickle: Unsupported global"
    ):
        load_checkpoint(path)
    assert not marker.exists()


def test_unsafe_optimizer_state_fails_at_save_and_leaves_nothing(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    with pytest.raises(CheckpointError, match="more than tensors and plain Python"):
        save_checkpoint(tmp_path / "ckpt", 3, {"w": torch.zeros(1)}, {"thing": _Payload(marker)}, {}, {})
    assert list((tmp_path / "ckpt").iterdir()) == [] and not marker.exists()


def test_saving_a_step_again_replaces_it(tmp_path: Path) -> None:
    _save(tmp_path, 5, value=1.0)
    path = _save(tmp_path, 5, value=2.0)
    assert torch.equal(load_checkpoint(path).model_state["w"], torch.full((3,), 2.0))
    assert [p.name for p in tmp_path.iterdir()] == ["step-000000000005"]


def test_latest_checkpoint_skips_deleted_corrupt_and_temporary(tmp_path: Path, store: RunStore) -> None:
    run, ckpts = store.create_run("pretrain", {}, seed=0), tmp_path / "ckpt"
    assert store.latest_checkpoint(run) is None
    for step in (10, 20, 30):
        store.add_checkpoint(run, step, _save(ckpts, step, value=step), {"train/loss": 1.0 / step})
    store.add_checkpoint(run, 30, ckpts / "step-000000000030", {"train/loss": 0.0})  # re-recorded: replaced
    assert [(c["step"], c["metrics"]) for c in store.checkpoints(run)] == [
        (10, {"train/loss": 0.1}),
        (20, {"train/loss": 0.05}),
        (30, {"train/loss": 0.0}),
    ]
    assert store.latest_checkpoint(run)["step"] == 30

    shutil.rmtree(ckpts / "step-000000000030")
    assert store.latest_checkpoint(run)["step"] == 20
    (ckpts / "step-000000000020" / "model.safetensors").write_bytes(b"half")  # a truncated write
    assert store.latest_checkpoint(run)["step"] == 10

    # A complete-looking folder that was never renamed into place, even if recorded, is never picked.
    tmp = ckpts / ".tmp-step-000000000040-abc"
    shutil.copytree(ckpts / "step-000000000010", tmp)
    store.add_checkpoint(run, 40, tmp, {})
    assert store.latest_checkpoint(run)["step"] == 10
    assert not is_complete(tmp)
    with pytest.raises(CheckpointError, match="never finished"):
        load_checkpoint(tmp)

    store.add_checkpoint(run, 50, _save(ckpts, 50, value=50.0), {})  # the leftover does not block saving
    latest = store.latest_checkpoint(run)
    assert latest["step"] == 50 and torch.equal(
        load_checkpoint(latest["path"]).model_state["w"], torch.full((3,), 50.0)
    )


def test_a_kickstart_that_never_acted_is_dropped_from_old_configs(tmp_path: Path) -> None:
    """Before kickstarting acted without a warm-up, an adaptation kept its source's kickstart_coef
    with imitation_steps 0 and trained by PPO alone; the migration makes its stored config say so."""
    from sqlite_utils import Database

    from transfer.runs.store import migrations

    path = tmp_path / "old.db"
    db = Database(sqlite3.connect(path))
    migrations.apply(db, stop_before="drop_inert_kickstart")
    store = RunStore(db, "old.db", path)
    inert = store.create_run("adapt", {"ppo": {"imitation_steps": 0, "kickstart_coef": 1.0}}, seed=0)
    warm = store.create_run("pretrain", {"ppo": {"imitation_steps": 100, "kickstart_coef": 1.0}}, seed=0)
    plain = store.create_run("pretrain", {"model": {"hidden": 64}}, seed=0)
    db.close()
    store = RunStore.open(path)
    # (and, as every run stored then, it trained with the plain value error: the next migration)
    assert store.get(inert)["config"]["ppo"] == {
        "imitation_steps": 0,
        "kickstart_coef": 0.0,
        "value_clip": False,
    }
    # it did act, after the warm-up
    assert store.get(warm)["config"]["ppo"] == {
        "imitation_steps": 100,
        "kickstart_coef": 1.0,
        "value_clip": False,
    }
    assert store.get(plain)["config"] == {"model": {"hidden": 64}}
