"""`transfer pack` / `unpack`: a pretrain run carried to a registry elsewhere, with its trainer
state and lineage, on real registries, real checkpoint folders and one real smoke pretrain."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from cli import app
from transfer.errors import UserError
from transfer.runs.checkpoints import load_checkpoint, save_checkpoint
from transfer.runs.folders import checkpoint_dir
from transfer.runs.packs import CHECKPOINT, PACK, pack_run, unpack
from transfer.runs.refs import branch_lineage
from transfer.runs.store import RunStore

runner = CliRunner()


def _adam_checkpoint(folder: Path, step: int) -> Path:
    """A checkpoint with real Adam moments (one step taken) and trainer counters, as training writes."""
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    return save_checkpoint(
        folder,
        step,
        model.state_dict(),
        opt.state_dict(),
        {"ppo": {"lr": 1e-2}},
        {"step": step, "updates": step // 10, "generator": [1, 2, 3]},
    )


def _lineage(db: Path) -> tuple[RunStore, str, str]:
    """Run `a` (finished, checkpoints 10 and 20) and `b`, branched from it at 10, still running in
    this process (checkpoints 30 and 40), each with a metric every 5 steps."""
    store = RunStore.open(db)
    a = store.create_run("pretrain", {"model": {"x": 1}, "run": {"seed": 0}}, seed=0)
    for s in (5, 10, 15, 20):
        store.log_metrics(a, s, {"train/success_rate": s / 100})
    for s in (10, 20):
        store.add_checkpoint(a, s, _adam_checkpoint(checkpoint_dir(db, a), s), {})
    store.finish(a, {"steps": 20})
    b = store.create_run(
        "pretrain", {"model": {"x": 1}, "run": {"seed": 0}}, seed=0, parent=a, parent_step=10
    )
    for s in (15, 20, 25, 30, 35, 40):
        store.log_metrics(b, s, {"train/success_rate": s / 50, "losses/value": float("nan")})
    for s in (30, 40):
        store.add_checkpoint(b, s, _adam_checkpoint(checkpoint_dir(db, b), s), {})
    return store, a, b


def test_a_pack_carries_the_run_its_lineage_and_its_trainer_state(tmp_path: Path) -> None:
    store, a, b = _lineage(tmp_path / "here" / "runs.db")
    run, step, folder = pack_run(RunStore.open(tmp_path / "here" / "runs.db"), f"{b}:30", tmp_path / "pack")
    assert (run, step) == (b, 30) and sorted(p.name for p in folder.iterdir()) == [CHECKPOINT, PACK]
    doc = json.loads((folder / PACK).read_text())
    assert [r["id"] for r in doc["runs"]] == [a, b]
    # b is still running here; elsewhere it can only be resumed. a's metrics stop where b began.
    assert [r["status"] for r in doc["runs"]] == ["finished", "crashed"]
    assert sorted({(r, s) for r, s, _, _ in doc["metrics"]}) == sorted(
        [(a, 5), (a, 10), (b, 15), (b, 20), (b, 25), (b, 30)]
    )
    original = Path(store.checkpoints(b)[0]["path"])

    shutil.rmtree(tmp_path / "here")  # the pack alone must do
    db = tmp_path / "there" / "runs.db"
    assert unpack(RunStore.open(db), folder) == (b, 30)
    there = RunStore.open(db)
    assert [r["id"] for r in there.list_runs()] == [a, b]
    assert (
        there.get(b)["parent"] == a
        and there.get(b)["parent_step"] == 10
        and there.get(b)["status"] == "crashed"
    )
    assert [(c, u) for c, u in ((r["id"], u) for r, u in branch_lineage(there, b))] == [(a, 10), (b, None)]
    assert [m["value"] for m in there.metrics(b, "train/success_rate")] == [0.3, 0.4, 0.5, 0.6]
    assert [m["step"] for m in there.metrics(a)] == [5, 10]
    [ck] = there.checkpoints(b)
    assert ck["step"] == 30 and Path(ck["path"]).parent == checkpoint_dir(db, b)
    loaded = load_checkpoint(ck["path"])
    # The trainer's counters, sampling RNG and Adam moments travel, not only the weights.
    assert loaded.extra == {"step": 30, "updates": 3, "generator": [1, 2, 3]}
    assert loaded.optimizer_state["state"][0]["exp_avg_sq"].abs().sum() > 0
    assert (Path(ck["path"]) / "optimizer.pt").read_bytes() == (
        folder / CHECKPOINT / "optimizer.pt"
    ).read_bytes()
    assert original.name == Path(ck["path"]).name

    # Importing it again changes nothing; a pack of the same run at another step is refused.
    def state() -> tuple:
        s = RunStore.open(db)
        return (s.list_runs(), [_rows(s.metrics(r), 10**9) for r in (a, b)], s.checkpoints(b))

    before = state()
    assert unpack(RunStore.open(db), folder) == (b, 30)
    assert state() == before
    there.reopen(b)  # crashed: `transfer resume` takes it
    assert there.get(b)["status"] == "running"


def test_a_branch_whose_start_was_inferred_keeps_its_lineage_and_evaluations_stay_behind(
    tmp_path: Path,
) -> None:
    """A branch made before `parent_step` was recorded: its start is inferred from the parent's
    checkpoints here, which do not travel, so the pack records it. A carried summary names no
    evaluation the registry elsewhere lacks; a second pack of a run already imported is refused."""
    here = tmp_path / "here" / "runs.db"
    store, a, _ = _lineage(here)
    old = store.create_run("pretrain", {"model": {"x": 1}, "run": {"seed": 0}}, seed=0, parent=a)
    for s in (15, 20):
        store.log_metrics(old, s, {"train/success_rate": 0.5})
    store.add_checkpoint(old, 20, _adam_checkpoint(checkpoint_dir(here, old), 20), {})
    store.add_checkpoint(old, 25, _adam_checkpoint(checkpoint_dir(here, old), 25), {})
    store.finish(
        old, {"steps": 25, "val_eval": "r-elsewhere", "val/success_rate": 0.5, "train/success_rate": 0.5}
    )
    assert [(r["id"], u) for r, u in branch_lineage(store, old)] == [(a, 10), (old, None)]
    folder = pack_run(RunStore.open(here), f"{old}:20", tmp_path / "pack")[2]
    db = tmp_path / "there" / "runs.db"
    unpack(RunStore.open(db), folder)
    there = RunStore.open(db)
    assert [(r["id"], u) for r, u in branch_lineage(there, old)] == [(a, 10), (old, None)]
    assert there.get(old)["status"] == "crashed"  # finished at 25, packed at 20
    assert there.get(old)["summary"] == {"steps": 25, "train/success_rate": 0.5}
    later = pack_run(RunStore.open(here), f"{old}:25", tmp_path / "later")[2]
    with pytest.raises(UserError, match=f"already holds run {old} at other steps"):
        unpack(RunStore.open(db), later)
    assert [c["step"] for c in RunStore.open(db).checkpoints(old)] == [20]


def test_bad_packs_are_refused_and_leave_the_registry_as_it_was(tmp_path: Path) -> None:
    here = tmp_path / "here" / "runs.db"
    store, a, b = _lineage(here)
    folder = pack_run(RunStore.open(here), b, tmp_path / "pack")[2]
    assert json.loads((folder / PACK).read_text())["step"] == 40
    with pytest.raises(UserError, match="exists; allowed: a path that does not exist yet"):
        pack_run(RunStore.open(here), b, folder)
    ev = store.create_run("eval", {}, seed=0, parent=b)
    with pytest.raises(UserError, match=f"--run {ev}: an eval run; allowed: a pretrain run"):
        pack_run(RunStore.open(here), ev, tmp_path / "p2")
    assert not (tmp_path / "p2").exists()

    # A registry that holds another run under the pack's id.
    other = RunStore.open(tmp_path / "other" / "runs.db")
    other.db["runs"].insert(
        {
            **store.db["runs"].get(b),
            "config": json.dumps({"model": {"x": 2}}),
            "parent": None,
            "parent_step": None,
        }
    )
    with pytest.raises(UserError, match=f"holds another run {b}"):
        unpack(RunStore.open(tmp_path / "other" / "runs.db"), folder)
    assert not checkpoint_dir(tmp_path / "other" / "runs.db", b).exists()

    tampered = tmp_path / "tampered"
    shutil.copytree(folder, tampered)
    blob = bytearray((tampered / CHECKPOINT / "optimizer.pt").read_bytes())
    blob[-5] ^= 1
    (tampered / CHECKPOINT / "optimizer.pt").write_bytes(bytes(blob))
    db = tmp_path / "there" / "runs.db"
    with pytest.raises(UserError, match="refused, checkpoint file .*optimizer.pt does not match its sha256"):
        unpack(RunStore.open(db), tampered)
    (tampered / PACK).unlink()
    with pytest.raises(UserError, match="not a pack, .*pack.json is missing"):
        unpack(RunStore.open(db), tampered)
    assert not db.exists() or RunStore.open(db).list_runs() == []


def _rows(metrics: list[dict], until: int) -> list[tuple[int, str, float | None]]:
    """Metric rows up to `until`, NaN as None (NaN never equals itself)."""
    return [
        (m["step"], m["name"], None if math.isnan(m["value"]) else m["value"])
        for m in metrics
        if m["step"] <= until
    ]


def test_a_packed_smoke_pretrain_resumes_in_another_registry(tmp_path: Path) -> None:
    """The CLI end to end: a real run packed at its first checkpoint, its registry deleted,
    unpacked elsewhere and resumed there to its end; bad input is one line, exit 2."""
    here = tmp_path / "here" / "runs.db"
    base = [
        "pretrain",
        "--preset",
        "smoke",
        "--db",
        str(here),
        "--set",
        "run.eval_episodes=0",
        "--set",
        "run.checkpoint_every=128",
    ]
    assert runner.invoke(app, base).exit_code == 0
    run = RunStore.open(here).list_runs()[0]["id"]
    carried = _rows(RunStore.open(here).metrics(run), 128)
    result = runner.invoke(
        app, ["pack", "--run", f"{run}:128", "--out", str(tmp_path / "pack"), "--db", str(here)]
    )
    assert result.exit_code == 0 and f"run {run} at step 128 packed" in result.stdout, result.output
    shutil.rmtree(tmp_path / "here")
    there = tmp_path / "there" / "runs.db"
    result = runner.invoke(app, ["unpack", str(tmp_path / "pack"), "--db", str(there)])
    assert result.exit_code == 0 and f"transfer resume {run}" in result.stdout, result.output
    result = runner.invoke(app, ["resume", run, "--db", str(there)])
    assert result.exit_code == 0, result.output
    done = RunStore.open(there).get(run)
    assert done["status"] == "finished" and done["summary"]["steps"] == 256
    metrics = RunStore.open(there).metrics(run)
    assert _rows(metrics, 128) == carried
    assert max(m["step"] for m in metrics) == 256
    for args, fragment in (
        (["unpack", str(tmp_path / "nope"), "--db", str(there)], "not a pack"),
        (
            ["pack", "--run", "r-00000000", "--out", str(tmp_path / "p"), "--db", str(there)],
            "no run 'r-00000000'",
        ),
        (
            ["pack", "--run", f"{run}:100", "--out", str(tmp_path / "p"), "--db", str(there)],
            "no checkpoint at step 100; allowed: latest, 128, 256",
        ),
    ):
        result = runner.invoke(app, args)
        assert result.exit_code == 2 and fragment in result.stderr and result.stderr.count("\n") == 1, (
            result.output
        )
    assert not (tmp_path / "p").exists()
