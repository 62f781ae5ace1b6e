"""`transfer pack --sweep` / `unpack`: an adaptation sweep carried to a new registry, on real smoke
sweeps in SAPIEN scenes (one finished, from a shipped agent; one killed mid-way, from a registry's
own run), then resumed or re-read there with the same `transfer sweep` command."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from cli import app
from transfer.runs.packs import PACK
from transfer.runs.shipped import ROOT_ENV
from transfer.runs.store import RunStore
from transfer.runs.sweep_packs import SOURCE, TRIALS

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
LAUNCH = "import sapien; _keep = sapien.render.RenderSystem(); from cli import main; main()"
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
SMALL = ["--preset", "smoke", "--set", "ppo.workers=0", "--set", "ppo.total_steps=128", "--seeds", "0"]
SMALL += ["--val-episodes", "2", "--test-episodes", "3", "--jobs", "1", "--lrs", "1e-4,3e-4"]


def _sweep_cmd(db: Path, src: str, *extra: str) -> list[str]:
    return [sys.executable, "-c", LAUNCH, "sweep", "--from", src, *SMALL, *extra, "--db", str(db)]


def _run(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _rows(db: Path, table: str) -> list[dict]:
    with sqlite3.connect(db, timeout=30) as con:
        con.row_factory = sqlite3.Row
        return [dict(r) for r in con.execute(f"SELECT * FROM {table} ORDER BY rowid")]


def _sweep_id(stdout: str) -> str:
    found = re.search(r"^sweep (s-[0-9a-f]{8}): \d+ trials$", stdout, re.M)
    assert found, stdout
    return found.group(1)


def _curve_cmd(db: Path, run: str, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "probes/val_curve.py",
        "--runs",
        f"{db}#{run}",
        "--episodes",
        "2",
        "--out",
        str(out / "vc"),
        *extra,
    ]


def _cli(args: list[str], env: dict[str, str] | None = None) -> str:
    result = runner.invoke(app, args, env=env)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, Path]:
    """A finished smoke pretrain (db, run id) and a folder where it ships as `pretrained:smoke`."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        db = tmp_path_factory.mktemp("source") / "runs.db"
        _cli(["pretrain", "--preset", "smoke", "--db", str(db)])
    finally:
        torch.set_num_threads(before)
    (run,) = RunStore.open(db).list_runs("pretrain")
    root = tmp_path_factory.mktemp("pretrained")
    _cli(["ship", "--run", run["id"], "--name", "smoke", "--out", str(root), "--db", str(db)])
    return db, run["id"], root


@pytest.fixture(scope="module")
def finished(source: tuple[Path, str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A finished sweep from `pretrained:smoke`, its table, and its pack; the registry it ran in is then removed."""
    _, _, root = source
    env = {**ENV, ROOT_ENV: str(root)}
    here = tmp_path_factory.mktemp("here") / "runs.db"
    sweep = _sweep_id(_run(_sweep_cmd(here, "pretrained:smoke"), env).stdout)
    table = _cli(["export", "--sweep", sweep, "--format", "md", "--db", str(here)])
    best = [t["run"] for t in _rows(here, "trials") if t["lr"] == _rows(here, "sweeps")[0]["best_lr"]]
    # scores the source zero-shot on val too
    curve = _run(_curve_cmd(here, best[0], tmp_path_factory.mktemp("curve")), env)
    pack = tmp_path_factory.mktemp("packs") / "sweep"
    said = _cli(["pack", "--sweep", sweep, "--out", str(pack), "--db", str(here)])
    shutil.rmtree(here.parent)  # the pack alone must do
    return {
        "sweep": sweep,
        "table": table,
        "pack": pack,
        "said": said,
        "env": env,
        "curve": json.loads(curve.stdout)["curves"],
        "best": best[0],
    }


def test_a_finished_sweep_travels_as_rows_and_is_only_reread_there(finished: dict, tmp_path: Path) -> None:
    pack, sweep, env = finished["pack"], finished["sweep"], finished["env"]
    assert f"sweep {sweep} (2 finished trials, 0 checkpoints) packed into" in finished["said"]
    assert sorted(p.name for p in pack.iterdir()) == [PACK]  # the shipped source is not carried: it ships

    there = tmp_path / "there" / "runs.db"
    said = _cli(["unpack", str(pack), "--db", str(there)], env={ROOT_ENV: env[ROOT_ENV]})
    assert f"sweep {sweep} (2 finished trials) is in" in said
    assert _cli(["export", "--sweep", sweep, "--format", "md", "--db", str(there)]) == finished["table"]
    plots = tmp_path / "plots"
    _cli(["plot", "--sweep", sweep, "--out", str(plots), "--db", str(there)])
    assert (plots / "adapt-curves.png").exists() and (plots / "pretrain-curves.png").exists()
    with sqlite3.connect(there) as con:
        assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    # The adaptation curve, its zero-shot start included, is read back there without playing.
    curve = _run(_curve_cmd(there, finished["best"], tmp_path, "--scored-only"), env)
    points = json.loads(curve.stdout)["curves"][0]["points"]
    assert points == finished["curve"][0]["points"] and points[0]["step"] == 0 and len(points) == 2

    runs, trials = _rows(there, "runs"), _rows(there, "trials")
    again = _run(_sweep_cmd(there, "pretrained:smoke"), env)
    assert _sweep_id(again.stdout) == sweep  # the imported source keeps its id, so the sweep's key matches
    # nothing trained or scored again
    assert _rows(there, "runs") == runs and _rows(there, "trials") == trials

    said = _cli(["unpack", str(pack), "--db", str(there)], env={ROOT_ENV: env[ROOT_ENV]})
    assert "was already in" in said and _rows(there, "runs") == runs


def test_a_sweep_killed_midway_goes_on_in_another_registry(
    source: tuple[Path, str, Path], tmp_path: Path
) -> None:
    src_db, src, _ = source
    here = tmp_path / "here" / "runs.db"
    here.parent.mkdir()
    with sqlite3.connect(src_db) as a, sqlite3.connect(here) as b:
        a.backup(b)
    cmd = lambda db: _sweep_cmd(db, src, "--set", "run.checkpoint_every=64")  # two checkpoints a trial
    proc = subprocess.Popen(
        cmd(here),
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            rows = _rows(here, "trials") if here.exists() else []
            if any(t["status"] == "finished" for t in rows) and any(t["status"] == "running" for t in rows):
                break
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
    at_kill = _rows(here, "trials")
    (done,) = [t for t in at_kill if t["status"] == "finished"]
    assert any(t["status"] == "running" for t in at_kill), (
        "the sweep finished before the kill landed; nothing was tested"
    )

    # A trial whose worker still runs is not packed: elsewhere it would run a second time.
    held = tmp_path / "held" / "runs.db"
    held.parent.mkdir()
    with sqlite3.connect(here) as a, sqlite3.connect(held) as b:
        a.backup(b)
        b.execute(
            "UPDATE trials SET status = 'running', pid = ?, host = ? WHERE status != 'finished'",
            [os.getpid(), socket.gethostname()],
        )
    refused = runner.invoke(
        app, ["pack", "--sweep", done["sweep"], "--out", str(tmp_path / "held-pack"), "--db", str(held)]
    )
    assert (
        refused.exit_code == 2 and "still running" in refused.output and not (tmp_path / "held-pack").exists()
    )

    pack = tmp_path / "pack"
    said = _cli(["pack", "--sweep", done["sweep"], "--out", str(pack), "--db", str(here)])
    # the source's, and the finished trial's for its test score
    assert "(1 finished trials, 2 checkpoints)" in said
    assert (pack / SOURCE).is_dir() and (pack / TRIALS / done["run"]).is_dir()
    doc = json.loads((pack / PACK).read_text())
    assert sorted(t["status"] for t in doc["trials"]) == ["finished", "pending"]

    there = tmp_path / "there" / "runs.db"
    _cli(["unpack", str(pack), "--db", str(there)])
    _run(cmd(there), ENV)
    after = _rows(there, "trials")
    assert all(t["status"] == "finished" for t in after)
    kept = next(t for t in after if t["lr"] == done["lr"])
    assert kept["run"] == done["run"] and kept["attempts"] == 1  # not trained again
    sweep = _rows(there, "sweeps")[0]
    assert sweep["status"] == "finished" and json.loads(sweep["summary"])["zero_shot"]
    best = [t for t in after if t["lr"] == sweep["best_lr"]]
    assert best and all(t["test_eval"] for t in best)

    # The kept trial's first checkpoint stayed behind: its curve has the source played zero-shot
    # (its checkpoint came with the pack) and the scored last point only, and says so.
    curve = _run(_curve_cmd(there, done["run"], tmp_path), ENV)
    (c,) = json.loads(curve.stdout)["curves"]
    assert [(p["step"], p["run"]) for p in c["points"]] == [(0, src), (128, done["run"])] and c[
        "missing"
    ] == [{"run": done["run"], "step": 64}]
    assert c["what"] == "sapien-scenes adaptation" and c["label"].endswith(", Adaptation Module {rollout=16}")
    assert "1 checkpoint(s) unscored and no longer on disk" in curve.stderr


def test_bad_sweep_packs_are_refused_and_leave_the_registry_as_it_was(
    source: tuple[Path, str, Path], finished: dict, tmp_path: Path
) -> None:
    _, _, root = source
    pack = finished["pack"]
    env = {ROOT_ENV: str(root)}
    # A registry that imported the same shipped agent under another id would resolve the name
    # there to that run, and the sweep would never be found again.
    other = tmp_path / "other" / "runs.db"
    _cli(["eval", "--run", "pretrained:smoke", "--episodes", "1", "--db", str(other)], env=env)
    before = _rows(other, "runs")
    result = runner.invoke(app, ["unpack", str(pack), "--db", str(other)], env=env)
    assert (
        result.exit_code == 2
        and "has not imported it yet" in result.output
        and len(result.output.strip().splitlines()) == 1
    )
    assert _rows(other, "runs") == before and _rows(other, "sweeps") == []

    # A pack whose source is another agent than the one shipped here.
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(root, elsewhere)
    prov = json.loads((elsewhere / "smoke" / "provenance.json").read_text())
    doc = json.loads((pack / PACK).read_text())
    doc["source"]["imported"] = "smoke:" + "0" * 64
    forged = tmp_path / "forged"
    shutil.copytree(pack, forged)
    (forged / PACK).write_text(json.dumps(doc))
    result = runner.invoke(app, ["unpack", str(forged), "--db", str(tmp_path / "new" / "runs.db")], env=env)
    assert result.exit_code == 2 and prov["sha256"][:12] in result.output, result.output

    for args, fragment in [
        (["pack", "--out", str(tmp_path / "p")], "give one of --run"),
        (["pack", "--run", "r-1", "--sweep", "s-1", "--out", str(tmp_path / "p")], "give one of --run"),
        (
            ["pack", "--sweep", "s-nope", "--out", str(tmp_path / "p"), "--db", str(other)],
            "no sweep 's-nope'",
        ),
        (["pack", "--sweep", "s-nope", "--out", str(pack), "--db", str(other)], "exists"),
    ]:
        result = runner.invoke(app, args)
        assert result.exit_code == 2 and fragment in result.output, (args, result.output)
    assert not (tmp_path / "p").exists()
