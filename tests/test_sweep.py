"""`transfer sweep`, `export` and `plot` end to end: real smoke adaptations in SAPIEN scenes, sweeps
killed with SIGKILL and resumed, concurrent sweeps on one SQLite file, tables and plots from it.

Speed on a 2-core machine: sweeps train in their own process (`ppo.workers=0`) with one torch
thread (OpenMP's spin-waiting threads otherwise starve lavapipe's render threads), and the
launcher keeps one SAPIEN render system alive, because SAPIEN rebuilds its Vulkan device (~5 s)
every time the last scene of a process is closed, which a sweep does several times per trial.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from registries import SMOKE_TRIALS, copy_registry, smoke_source
from typer.testing import CliRunner

from cli import app
from transfer.codebook_stats import dead_codes, perplexity
from transfer.errors import UserError
from transfer.jobs.sweep import SweepSpec, best_lr, open_sweep
from transfer.runs.checkpoints import load_checkpoint, save_checkpoint
from transfer.runs.folders import checkpoint_dir
from transfer.runs.shipped import ROOT_ENV
from transfer.runs.store import RunStore
from transfer.runs.sweeps import claim_trial, trials

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
LAUNCH = "import sapien; _keep = sapien.render.RenderSystem(); from cli import main; main()"
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
SMALL = [*SMOKE_TRIALS, "--jobs", "1"]
LRS = "1e-4,3e-4"


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """One finished smoke pretrain shared by the module: (db, run id). Tests copy the db."""
    return smoke_source(tmp_path_factory.mktemp("source"))


_copy = copy_registry


def _raw(db: Path) -> sqlite3.Connection:
    """A plain connection: asserts read the file, not the store's (crash-marking) view of it."""
    con = sqlite3.connect(db, timeout=30)
    con.row_factory = sqlite3.Row
    return con


def _trial_rows(db: Path) -> list[dict]:
    with _raw(db) as con:
        return [dict(r) for r in con.execute("SELECT * FROM trials ORDER BY sweep, lr, seed")]


def _run_rows(db: Path) -> dict[str, dict]:
    with _raw(db) as con:
        return {
            r["id"]: {**dict(r), "config": json.loads(r["config"])} for r in con.execute("SELECT * FROM runs")
        }


def _sweep_cmd(db: Path, src: str, lrs: str = LRS) -> list[str]:
    return [sys.executable, "-c", LAUNCH, "sweep", "--from", src, "--lrs", lrs, *SMALL, "--db", str(db)]


def _spawn(cmd: list[str], env: dict[str, str] = ENV) -> subprocess.Popen:
    return subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _run(cmd: list[str], env: dict[str, str] = ENV, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def _sweep_id(stdout: str) -> str:
    found = re.search(r"^sweep (s-[0-9a-f]{8}): \d+ trials$", stdout, re.M)
    assert found, stdout
    return found.group(1)


# --- kill and resume ----------------------------------------------------------------------------


def _one_done_one_running(rows: list[dict]) -> bool:
    return any(t["status"] == "finished" for t in rows) and any(
        t["status"] == "running" and t["run"] for t in rows
    )


def _kill_mid_sweep(
    cmd: list[str], db: Path, env: dict[str, str], when: Callable[[list[dict]], bool] = _one_done_one_running
) -> list[dict]:
    """Start the sweep and SIGKILL its whole process group once its trial rows satisfy `when`
    (by default: one trial finished and another running); the trial rows it saw then."""
    proc = _spawn(cmd, env)
    seen = None
    try:
        deadline = time.time() + 180
        while time.time() < deadline and proc.poll() is None:
            try:
                rows = _trial_rows(db) if db.exists() else []
            except sqlite3.OperationalError as e:  # the sweep is still creating the registry's tables
                assert "no such table" in str(e), e
                rows = []
            if when(rows):
                seen = rows
                break
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        _, stderr = proc.communicate()
    assert seen is not None, f"never saw the trials it waited for (rc {proc.returncode}): {stderr[-3000:]}"
    return seen


def _kill_and_resume(cmd: list[str], db: Path, env: dict[str, str]) -> dict:
    """The sweep killed mid-way, then the same command run to completion, then once more: what each step left behind."""
    seen = _kill_mid_sweep(cmd, db, env)
    at_kill = _trial_rows(db)
    runs_at_kill = _run_rows(db)
    second = _run(cmd, env)
    runs_after = _run_rows(db)
    trials_after = _trial_rows(db)
    third = _run(cmd, env)
    return {
        "db": db,
        "seen": seen,
        "at_kill": at_kill,
        "runs_at_kill": runs_at_kill,
        "second": second,
        "runs_after": runs_after,
        "trials_after": trials_after,
        "third": third,
        "sweep": _sweep_id(second.stdout),
    }


@pytest.fixture(scope="module")
def resumed(source: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A sweep from a registry's own pretrain run, killed with one trial finished and one running, then resumed."""
    src_db, src = source
    db = _copy(src_db, tmp_path_factory.mktemp("kill"))
    return {**_kill_and_resume(_sweep_cmd(db, src), db, ENV), "src": src}


@pytest.fixture(scope="module")
def resumed_shipped(source: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The demo's path: the source shipped as `pretrained:smoke`, then a sweep from that name into
    a new registry that never trained it, killed mid-way and resumed."""
    src_db, src = source
    root = tmp_path_factory.mktemp("pretrained")
    shipped = runner.invoke(
        app, ["ship", "--run", src, "--name", "smoke", "--out", str(root), "--db", str(src_db)]
    )
    assert shipped.exit_code == 0, shipped.output
    db = tmp_path_factory.mktemp("kill-shipped") / "runs.db"
    return {
        **_kill_and_resume(_sweep_cmd(db, "pretrained:smoke"), db, {**ENV, ROOT_ENV: str(root)}),
        "root": root,
    }


@pytest.mark.parametrize("which", ["resumed", "resumed_shipped"])
def test_sweep_resumes_after_a_kill_with_no_lost_or_duplicated_trial(
    which: str, request: pytest.FixtureRequest
) -> None:
    r = request.getfixturevalue(which)
    assert r["second"].returncode == 0, r["second"].stderr[-3000:]
    finished_before = next(t for t in r["at_kill"] if t["status"] == "finished")
    killed = next(t for t in r["at_kill"] if t["status"] != "finished")
    assert killed["status"] == "running" and killed["run"], (
        "the running trial finished before the kill landed; nothing was tested"
    )
    assert r["runs_at_kill"][killed["run"]]["status"] == "running"  # killed mid-run, not after it ended

    rows = r["trials_after"]
    assert [(t["lr"], t["seed"]) for t in rows] == [(1e-4, 0), (3e-4, 0)]
    assert all(t["status"] == "finished" for t in rows)
    by_lr = {t["lr"]: t for t in rows}
    kept, rerun = by_lr[finished_before["lr"]], by_lr[killed["lr"]]
    assert (
        kept["run"] == finished_before["run"]
        and kept["val_eval"] == finished_before["val_eval"]
        and kept["attempts"] == 1
    )
    assert rerun["attempts"] == 2 and rerun["run"] != killed["run"]

    runs = r["runs_after"]
    assert runs[killed["run"]]["status"] == "crashed" and runs[killed["run"]]["kind"] == "adapt"
    adapt_runs = [x for x in runs.values() if x["kind"] == "adapt"]
    assert sorted(x["id"] for x in adapt_runs) == sorted([kept["run"], rerun["run"], killed["run"]])
    assert not [x["id"] for x in runs.values() if x["status"] == "running"]
    with _raw(r["db"]) as con:
        for run in (kept["run"], rerun["run"]):
            assert con.execute("SELECT COUNT(*) FROM metrics WHERE run = ?", [run]).fetchone()[0] > 0
            dup = con.execute(
                "SELECT step, name, COUNT(*) FROM metrics WHERE run = ? GROUP BY step, name HAVING COUNT(*) > 1",
                [run],
            ).fetchall()
            assert not dup, dup
        sweep = dict(con.execute("SELECT * FROM sweeps WHERE id = ?", [r["sweep"]]).fetchone())
    assert sweep["status"] == "finished" and sweep["best_lr"] in (1e-4, 3e-4)
    assert list(json.loads(sweep["summary"])["zero_shot"]) == ["0"]


@pytest.mark.parametrize("which", ["resumed", "resumed_shipped"])
def test_rerunning_a_finished_sweep_does_no_new_work(which: str, request: pytest.FixtureRequest) -> None:
    r = request.getfixturevalue(which)
    assert r["third"].returncode == 0, r["third"].stderr[-3000:]
    assert _sweep_id(r["third"].stdout) == r["sweep"]
    assert _run_rows(r["db"]).keys() == r["runs_after"].keys()
    assert _trial_rows(r["db"]) == r["trials_after"]


def test_a_sweep_from_a_shipped_agent_imports_it_once_then_exports_and_plots(
    source: tuple[Path, str], resumed_shipped: dict, tmp_path: Path
) -> None:
    """Three sweep commands, one of them killed, import the shipped agent once; the table and the
    plots, the pretraining's included, are then made from a registry that holds nothing but what
    the sweep made."""
    r = resumed_shipped
    runs = _run_rows(r["db"])
    (imported,) = [x for x in runs.values() if x["kind"] == "pretrain"]
    summary = json.loads(imported["summary"])
    assert summary["imported"].startswith("smoke:") and summary["shipped"]["name"] == "smoke"
    with _raw(r["db"]) as con:
        sources = {
            json.loads(row["config"])["adapt"]["source"]
            for row in con.execute("SELECT config FROM runs WHERE kind = 'adapt'")
        }
    assert sources == {imported["id"]}
    db, sweep = str(r["db"]), r["sweep"]
    table = runner.invoke(app, ["export", "--sweep", sweep, "--format", "md", "--db", db])
    assert table.exit_code == 0, table.output
    assert "EmbCLIP-Codebook" in table.output
    out = tmp_path / "plots"
    plots = runner.invoke(app, ["plot", "--sweep", sweep, "--out", str(out), "--db", db])
    assert plots.exit_code == 0, plots.output
    assert all((out / f).exists() for f in ("pretrain-curves.png", "adapt-curves.png", "codebook-usage.png"))
    src_db, src = source
    trained = RunStore.open(src_db)
    u = np.asarray(trained.get(trained.get(src)["summary"]["val_eval"])["summary"]["codebook/usage"])
    stats = json.loads((out / "codebook.json").read_text())[
        "EmbCLIP-Codebook, Adaptation Module {rollout=16}"
    ]
    assert stats["pretrain_perplexity"] == pytest.approx(perplexity(u)) and stats[
        "pretrain_dead_codes"
    ] == dead_codes(u)
    curve = [
        (m["step"], m["value"]) for m in RunStore.open(r["db"]).metrics(imported["id"], "train/success_rate")
    ]
    # the smoke run logs < 200 points: all ship
    assert curve and curve == [(m["step"], m["value"]) for m in trained.metrics(src, "train/success_rate")]


# --- concurrency --------------------------------------------------------------------------------


def test_concurrent_sweeps_leave_a_consistent_registry(source: tuple[Path, str], tmp_path: Path) -> None:
    src_db, src = source
    db = _copy(src_db, tmp_path)
    same, other = _sweep_cmd(db, src), _sweep_cmd(db, src, "5e-4")
    procs = [_spawn(same), _spawn(same), _spawn(other)]
    outs = [p.communicate(timeout=400) for p in procs]
    for p, (_, stderr) in zip(procs, outs):
        assert p.returncode == 0, stderr[-3000:]
    ids = [_sweep_id(stdout) for stdout, _ in outs]
    assert ids[0] == ids[1] != ids[2]

    rows, runs = _trial_rows(db), _run_rows(db)
    assert sorted((t["sweep"], t["lr"], t["seed"]) for t in rows) == sorted(
        [(ids[0], 1e-4, 0), (ids[0], 3e-4, 0), (ids[2], 5e-4, 0)]
    )
    assert all(t["status"] == "finished" and t["attempts"] == 1 for t in rows), rows
    trial_runs = [t["run"] for t in rows]
    assert len(set(trial_runs)) == len(rows) and None not in trial_runs
    adapt_runs = [x for x in runs.values() if x["kind"] == "adapt"]
    assert sorted(x["id"] for x in adapt_runs) == sorted(trial_runs)
    assert all(x["status"] == "finished" and x["parent"] == src for x in adapt_runs)
    assert not [x["id"] for x in runs.values() if x["status"] != "finished"]

    evals = [x for x in runs.values() if x["kind"] == "eval"]
    zero_shot = [e for e in evals if e["parent"] == src and e["config"]["split"] == "test"]
    # One per seed, shared by both sweeps (the same source, checkpoint, episodes and seed), unless
    # both finalisers scored it at once before either had stored it.
    assert len(zero_shot) in (1, 2)
    with _raw(db) as con:
        sweeps = {s["id"]: dict(s) for s in con.execute("SELECT * FROM sweeps")}
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    assert {json.loads(sweeps[s]["summary"])["zero_shot"]["0"] for s in (ids[0], ids[2])} == {
        e["id"] for e in zero_shot
    }
    for t in rows:
        val = [e for e in evals if e["parent"] == t["run"] and e["config"]["split"] == "val"]
        test = [e for e in evals if e["parent"] == t["run"] and e["config"]["split"] == "test"]
        assert [e["id"] for e in val] == [t["val_eval"]]
        best = sweeps[t["sweep"]]["best_lr"] == t["lr"]
        assert [e["id"] for e in test] == ([t["test_eval"]] if best else []), t
    assert all(s["status"] == "finished" for s in sweeps.values())


# --- export -------------------------------------------------------------------------------------

STAT = r"([-\d.]+)"


def _stat(cell: str, pattern: str) -> tuple[str, str, str, bool]:
    found = re.fullmatch(pattern, cell)
    assert found, cell
    bold, plain, lo, hi = found.groups()
    return (bold or plain, lo, hi, bold is not None)


def _parse_md(text: str) -> list[dict]:
    rows = []
    for line in (
        text.strip().split("\n\n")[0].splitlines()[2:]
    ):  # the main table (paired differences follow a blank line)
        cells = line.strip().strip("|").split(" | ")
        cells = [c.strip() for c in cells]
        stats = [_stat(c, rf"(?:\*\*{STAT}\*\*|{STAT}) \[{STAT}, {STAT}\]") for c in cells[4:10]]
        rows.append(
            {
                "labels": cells[:3],
                "lr": None if cells[3] == "—" else cells[3],
                "stats": [s[:3] for s in stats],
                "best": [s[3] for s in stats],
                "n": cells[10],
                "seeds": cells[11],
            }
        )
    return rows


def _parse_csv(text: str) -> list[dict]:
    lines = list(csv.reader(io.StringIO(text)))
    assert lines[0][:4] == ["Benchmark", "Fine-tuned", "Model", "LR"] and lines[0][-2:] == ["n", "seeds"]
    return [
        {
            "labels": line[:3],
            "lr": line[3] or None,
            "stats": [tuple(line[4 + 3 * i : 7 + 3 * i]) for i in range(6)],
            "best": None,
            "n": line[22],
            "seeds": line[23],
        }
        for line in lines[1:]
    ]


def _parse_latex(text: str) -> list[dict]:
    lines = text.strip().splitlines()
    body = lines[lines.index(r"\midrule") + 1 : lines.index(r"\bottomrule")]
    rows, bench = [], None
    for line in body:
        if line == r"\midrule":
            continue
        assert line.endswith(r" \\"), line
        cells = line[:-3].split(" & ")
        bench = cells[0] or bench
        stats = [
            _stat(c, rf"(?:\\textbf\{{{STAT}\}}|{STAT}) \{{\\scriptsize \[{STAT}, {STAT}\]\}}")
            for c in cells[4:10]
        ]
        rows.append(
            {
                # a label as written, LaTeX's escapes undone (a fine-tuned part's {switches} are \{...\})
                "labels": [re.sub(r"\\([{}_&%$#])", r"\1", c) for c in (bench, *cells[1:3])],
                "lr": None if cells[3] == "---" else cells[3],
                "stats": [s[:3] for s in stats],
                "best": [s[3] for s in stats],
                "n": cells[10],
                "seeds": cells[11],
            }
        )
    return rows


def _parse_json(text: str) -> list[dict]:
    doc = json.loads(text)
    keys = [c["key"] for c in doc["columns"]]
    return [
        {
            "labels": [r["benchmark"], r["finetuned"], r["model"]],
            "lr": r["lr"],
            "stats": [(r["cells"][k]["mean"], r["cells"][k]["lo"], r["cells"][k]["hi"]) for k in keys],
            "best": [r["cells"][k]["best"] for k in keys],
            "n": r["n"],
            "seeds": r["seeds"],
        }
        for r in doc["rows"]
    ]


def _numbers(row: dict) -> list[float]:
    return [float(x) for s in row["stats"] for x in s] + [int(row["n"]), int(row["seeds"])]


def test_exported_formats_agree_on_every_number(resumed: dict, tmp_path: Path) -> None:
    db, sweep = str(resumed["db"]), resumed["sweep"]
    texts = {}
    for fmt in ("md", "csv", "latex", "json"):
        result = runner.invoke(app, ["export", "--sweep", sweep, "--format", fmt, "--db", db])
        assert result.exit_code == 0, result.output
        texts[fmt] = result.stdout
    parsed = {
        "md": _parse_md(texts["md"]),
        "csv": _parse_csv(texts["csv"]),
        "latex": _parse_latex(texts["latex"]),
        "json": _parse_json(texts["json"]),
    }
    ref = parsed["json"]
    best = RunStore.open(db).db.execute("SELECT best_lr FROM sweeps WHERE id = ?", [sweep]).fetchone()[0]
    assert [r["labels"][1] for r in ref] == ["Zero-shot", "Adaptation Module {rollout=16}"]
    assert [r["lr"] for r in ref] == [None, best]
    assert all(
        r["labels"][0] == "sapien-scenes"
        and r["labels"][2] == "EmbCLIP-Codebook"
        and r["n"] == 3
        and r["seeds"] == 1
        for r in ref
    )
    for fmt, rows in parsed.items():
        assert len(rows) == len(ref), fmt
        for row, want in zip(rows, ref):
            assert row["labels"] == want["labels"], fmt
            assert (None if row["lr"] is None else float(row["lr"])) == want["lr"], fmt
            assert _numbers(row) == _numbers(want), fmt
            if row["best"] is not None:
                assert row["best"] == want["best"], fmt
    # The text formats print the very same strings.
    assert (
        [r["stats"] for r in parsed["md"]]
        == [r["stats"] for r in parsed["csv"]]
        == [r["stats"] for r in parsed["latex"]]
    )
    # And they are the episodes' numbers: SR and EL of the zero-shot row from its episode rows.
    store = RunStore.open(db)
    zero = json.loads(store.db.execute("SELECT summary FROM sweeps WHERE id = ?", [sweep]).fetchone()[0])[
        "zero_shot"
    ]["0"]
    eps = store.episodes(zero)
    assert ref[0]["stats"][0][0] == round(100 * np.mean([e["success"] for e in eps]), 1)
    assert ref[0]["stats"][1][0] == float(f"{np.mean([e['length'] for e in eps]):.1f}")


def test_export_out_writes_the_file_and_bad_format_is_refused(resumed: dict, tmp_path: Path) -> None:
    db, sweep = str(resumed["db"]), resumed["sweep"]
    printed = runner.invoke(app, ["export", "--sweep", sweep, "--format", "csv", "--db", db]).stdout
    out = tmp_path / "table.csv"
    result = runner.invoke(
        app, ["export", "--sweep", sweep, "--format", "csv", "--out", str(out), "--db", db]
    )
    assert result.exit_code == 0, result.output
    assert out.read_text() == printed
    bad = runner.invoke(app, ["export", "--sweep", sweep, "--format", "bogus", "--db", db])
    assert bad.exit_code == 2
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown format 'bogus'; allowed: md, csv, latex, json" in lines[0]
    missing = runner.invoke(app, ["export", "--sweep", "s-00000000", "--db", db])
    assert missing.exit_code == 2 and f"no sweep 's-00000000'; allowed: {sweep}" in missing.stderr


def test_export_by_goal_cuts_each_row_into_its_goals(resumed: dict) -> None:
    """Each goal's rows hold that goal's episodes of the registry, and together all of them."""
    db, sweep = str(resumed["db"]), resumed["sweep"]
    result = runner.invoke(app, ["export", "--sweep", sweep, "--by", "goal", "--format", "json", "--db", db])
    assert result.exit_code == 0, result.output
    rows = _parse_json(result.stdout)
    store = RunStore.open(db)
    zero = json.loads(store.db.execute("SELECT summary FROM sweeps WHERE id = ?", [sweep]).fetchone()[0])[
        "zero_shot"
    ]["0"]
    eps = store.episodes(zero)
    goals = sorted({e["goal"] for e in eps})
    zero_rows = {r["labels"][0]: r for r in rows if r["labels"][1] == "Zero-shot"}
    assert sorted(zero_rows) == [f"sapien-scenes: {g}" for g in goals]
    for g in goals:
        mine = [e for e in eps if e["goal"] == g]
        assert zero_rows[f"sapien-scenes: {g}"]["n"] == len(mine)
        assert zero_rows[f"sapien-scenes: {g}"]["stats"][0][0] == round(
            100 * np.mean([e["success"] for e in mine]), 1
        )
    assert sum(r["n"] for r in rows) == sum(
        r["n"]
        for r in _parse_json(
            runner.invoke(app, ["export", "--sweep", sweep, "--format", "json", "--db", db]).stdout
        )
    )
    bad = runner.invoke(app, ["export", "--sweep", sweep, "--by", "house", "--db", db])
    assert bad.exit_code == 2 and bad.stderr.strip() == "error: unknown --by 'house'; allowed: goal"


# --- plots --------------------------------------------------------------------------------------


def test_videos_replay_the_adapted_agents_test_episodes(resumed: dict, tmp_path: Path) -> None:
    """`transfer videos`: the best lr's adapted agent on its first test episode, in SAPIEN, from the
    registry alone; an unfinished or unknown sweep is refused in one line before any video."""
    import imageio.v2 as imageio

    db, sweep = str(resumed["db"]), resumed["sweep"]
    out = tmp_path / "videos"
    result = runner.invoke(app, ["videos", "--sweep", sweep, "--count", "1", "--out", str(out), "--db", db])
    assert result.exit_code == 0, result.output
    (best,) = _raw(resumed["db"]).execute("SELECT best_lr FROM sweeps WHERE id = ?", [sweep]).fetchone()
    (trial,) = [t for t in _trial_rows(resumed["db"]) if t["lr"] == best]
    (episode, *_) = RunStore.open(resumed["db"]).episodes(trial["test_eval"])
    with imageio.get_reader(out / sweep / "episode-000.mp4") as reader:
        frames = sum(1 for _ in reader.iter_data())
    assert frames == len(episode["actions"]) + 1 and (out / sweep / "episode-000.gif").exists()
    bad = runner.invoke(app, ["videos", "--sweep", "s-00000000", "--out", str(tmp_path / "no"), "--db", db])
    assert bad.exit_code == 2 and len(bad.stderr.strip().splitlines()) == 1 and not (tmp_path / "no").exists()


def _chromium(*args: str) -> str:
    """Debian's chromium (scripts/system-deps.sh installs it), headless, with time for the page's script."""
    cmd = [
        "chromium",
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        "--virtual-time-budget=10000",
    ]
    done = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_report_is_one_page_a_browser_loads_whole_with_the_exported_numbers(
    resumed: dict, tmp_path: Path
) -> None:
    db, sweep = str(resumed["db"]), resumed["sweep"]
    out = tmp_path / "report"
    result = runner.invoke(app, ["report", "--sweep", sweep, "--out", str(out), "--db", db])
    assert result.exit_code == 0, result.output
    page = out / "index.html"
    text = page.read_text()
    assert "://" not in text.replace(page.as_uri(), "")  # offline: relative links only
    assert "transfer sweep --from" in text and f"transfer report --sweep {sweep}" in text
    dom = _chromium("--dump-dom", page.as_uri())
    found = re.search(r'<pre id="resource-check"[^>]*>(.*?)</pre>', dom)
    assert found, dom[-2000:]
    check = json.loads(found.group(1))
    shown = text.count("<img ") + text.count("<video ")
    assert check == {"resources": shown, "failed": []} and shown >= 4, check
    doc = json.loads((out / "table.json").read_text())
    for kind, want in (("row", doc["rows"]), ("difference", doc["differences"])):
        got = [
            dict(re.findall(r'data-key="(\w+)" data-mean="([^"]+)"', tr))
            for tr in re.findall(rf'<tr class="{kind}">(.*?)</tr>', dom, re.S)
        ]
        assert len(got) == len(want) and (got or kind == "difference"), kind  # one model here: no pair
        for g, w in zip(got, want):
            assert {k: float(v) for k, v in g.items()} == {k: c["mean"] for k, c in w["cells"].items()}, kind
    shot = tmp_path / "shot.png"
    _chromium(f"--screenshot={shot}", "--window-size=1280,2000", page.as_uri())
    with Image.open(shot) as im:
        assert (
            im.size == (1280, 2000)
            and len(np.unique(np.asarray(im.convert("RGB")).reshape(-1, 3), axis=0)) > 50
        )
    # Bad input: one line, exit 2, and nothing written or removed.
    (tmp_path / "file").write_text("x")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    for args, fragment in (
        (["--sweep", "s-00000000", "--out", str(tmp_path / "new")], "s-00000000"),
        (["--sweep", sweep, "--out", str(tmp_path / "file")], "exists and is not a folder"),
        (["--sweep", sweep, "--out", str(tmp_path / "mine")], "is a folder with no index.html"),
    ):
        bad = runner.invoke(app, ["report", *args, "--db", db])
        assert bad.exit_code == 2 and fragment in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, (
            args
        )
    assert not (tmp_path / "new").exists() and (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_plot_writes_pngs_and_codebook_stats(resumed: dict, tmp_path: Path) -> None:
    db, sweep = str(resumed["db"]), resumed["sweep"]
    out = tmp_path / "plots"
    result = runner.invoke(app, ["plot", "--sweep", sweep, "--out", str(out), "--db", db])
    assert result.exit_code == 0, result.output
    for name in ("pretrain-curves.png", "adapt-curves.png", "topdown.png", "codebook-usage.png"):
        with Image.open(out / name) as im:
            assert im.format == "PNG" and im.width >= 200 and im.height >= 150, name
            pixels = np.asarray(im.convert("RGB")).reshape(-1, 3)
        assert len(np.unique(pixels, axis=0)) > 20, f"{name} is nearly blank"
    stats = json.loads((out / "codebook.json").read_text())
    assert list(stats) == [
        "EmbCLIP-Codebook, Adaptation Module {rollout=16}"
    ]  # the agent, and what of it was adapted how
    s = stats["EmbCLIP-Codebook, Adaptation Module {rollout=16}"]
    assert set(s) == {
        "pretrain_perplexity",
        "pretrain_dead_codes",
        "adapted_perplexity",
        "adapted_dead_codes",
        "drift_zero_shot_bits",
        "drift_adapted_bits",
    }
    k = 32  # the smoke preset's codebook_size
    assert 1 <= s["pretrain_perplexity"] <= k and 1 <= s["adapted_perplexity"] <= k
    assert 0 <= s["pretrain_dead_codes"] <= k and isinstance(s["adapted_dead_codes"], int)
    assert all(math.isfinite(s[x]) and s[x] >= 0 for x in ("drift_zero_shot_bits", "drift_adapted_bits"))
    store = RunStore.open(db)
    u = np.asarray(store.get(store.get(resumed["src"])["summary"]["val_eval"])["summary"]["codebook/usage"])
    assert s["pretrain_perplexity"] == pytest.approx(perplexity(u)) and s[
        "pretrain_dead_codes"
    ] == dead_codes(u)
    as_file = tmp_path / "a-file"
    as_file.write_text("x")
    refused = runner.invoke(app, ["plot", "--sweep", sweep, "--out", str(as_file), "--db", db])
    assert refused.exit_code == 2 and "is a file" in refused.stderr


def test_plot_removes_the_optional_pictures_it_did_not_write(resumed: dict, tmp_path: Path) -> None:
    """A folder an earlier plot filled keeps no codebook picture or map of it once a plot without
    code usage (here: the evaluations' usage struck from a copy of the registry), of another
    source, is written there."""
    db = tmp_path / "copy.db"
    with _raw(resumed["db"]) as src, sqlite3.connect(db) as dst:
        src.backup(dst)
    with sqlite3.connect(db) as con:
        for run_id, summary in con.execute("SELECT id, summary FROM runs WHERE kind = 'eval'").fetchall():
            s = json.loads(summary)
            s.pop("codebook/usage", None)
            con.execute("UPDATE runs SET summary = ? WHERE id = ?", (json.dumps(s), run_id))
    out = tmp_path / "plots"
    out.mkdir()
    for stale in ("codebook-usage.png", "codebook.json", "topdown-r-0ther000.png"):
        (out / stale).write_text("from an earlier plot")
    result = runner.invoke(app, ["plot", "--sweep", resumed["sweep"], "--out", str(out), "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == [
        "adapt-curves.png",
        "pretrain-curves.png",
        f"topdown-{resumed['sweep']}.png",
        "topdown.png",
    ]


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--lrs", "1e-4,abc"], "--lrs '1e-4,abc' is not a comma list of numbers"),
        (["--lrs", "0,1e-4"], "each learning rate must be in (0, 1)"),
        (["--seeds", "0,0"], "seeds must be distinct integers >= 0"),
        (
            ["--seeds", "0,1", "--lr-seeds", "2"],
            "--lr-seeds 2 not in --seeds 0,1; allowed: a subset of --seeds",
        ),
        (["--lr-seeds", "x"], "--lr-seeds 'x' is not a comma list of integers"),
        (["--jobs", "0"], "--jobs must be at least 1"),
        (["--val-episodes", "0"], "--val-episodes and --test-episodes must be at least 1"),
        (
            ["--freeze", "decoder"],
            "unknown group 'decoder'; allowed: backbone, adaptation, scorer, codebook, policy or none",
        ),
        (["--set", "model.hidden=32"], "model.* and domain.resolution come from the pretrained run"),
    ],
)
def test_bad_sweep_input_exits_2_and_writes_nothing(
    source: tuple[Path, str], tmp_path: Path, args: list[str], fragment: str
) -> None:
    src_db, src = source
    db = _copy(src_db, tmp_path)
    runs_before = _run_rows(db).keys()
    result = runner.invoke(
        app,
        ["sweep", "--from", src, "--lrs", LRS, "--seeds", "0", "--preset", "smoke", "--db", str(db), *args],
    )
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert _run_rows(db).keys() == runs_before and _trial_rows(db) == []


def test_sweep_from_a_checkpoint_of_another_architecture_fails_before_the_sweep_exists(
    source: tuple[Path, str], tmp_path: Path
) -> None:
    """The config says EmbCLIP but the weights are EmbCLIP-Codebook's: refused like bad input, not as crashed trials to rerun."""
    src_db, src = source
    db = _copy(src_db, tmp_path)
    store = RunStore.open(db)
    config = store.get(src)["config"]
    state = load_checkpoint(store.checkpoints(src)[-1]["path"]).model_state
    config = {**config, "model": {**config["model"], "bottleneck": "none"}}
    run = store.create_run("pretrain", config, seed=0)
    store.add_checkpoint(run, 256, save_checkpoint(checkpoint_dir(db, run), 256, state, {}, config, {}), {})
    store.finish(run, {"steps": 256})
    result = runner.invoke(
        app, ["sweep", "--from", run, "--lrs", LRS, "--seeds", "0", "--preset", "smoke", "--db", str(db)]
    )
    assert result.exit_code == 2, result.output
    assert f"--from {run}: checkpoint is of another architecture" in result.stderr
    with _raw(db) as con:
        assert con.execute("SELECT COUNT(*) FROM sweeps").fetchone()[0] == 0


# --- units --------------------------------------------------------------------------------------


def _t(lr: float, sr: float, spl: float) -> dict:
    return {"lr": lr, "val_sr": sr, "val_spl": spl}


def test_best_lr_takes_the_highest_mean_val_sr() -> None:
    rows = [
        _t(1e-4, 1.0, 0.9),
        _t(1e-4, 0.0, 0.0),  # the best single seed, but mean 0.5
        _t(2e-4, 0.6, 0.1),
        _t(2e-4, 0.5, 0.1),  # mean 0.55
        _t(3e-4, 0.4, 0.4),
        _t(3e-4, 0.4, 0.4),
    ]
    assert best_lr(rows) == 2e-4


def test_best_lr_breaks_sr_ties_on_spl_then_on_the_smaller_lr() -> None:
    assert best_lr([_t(3e-4, 0.5, 0.30), _t(1e-4, 0.5, 0.20), _t(2e-4, 0.5, 0.25)]) == 3e-4
    assert best_lr([_t(3e-4, 0.5, 0.2), _t(2e-4, 0.5, 0.2), _t(4e-4, 0.5, 0.2)]) == 2e-4


def test_best_lr_sees_a_tie_in_mean_sr_through_float_rounding() -> None:
    # 0.1 + 0.2 != 0.15 + 0.15 in binary floats, yet both lrs solved the same share of val episodes.
    rows = [_t(1e-4, 0.1, 0.1), _t(1e-4, 0.2, 0.1), _t(2e-4, 0.15, 0.3), _t(2e-4, 0.15, 0.3)]
    assert best_lr(rows) == 2e-4


def test_sweep_key_ignores_the_order_of_lrs_and_seeds() -> None:
    a = SweepSpec("r-1", "sapien-scenes", "policy,codebook", (3e-4, 1e-4), (1, 0))
    b = SweepSpec("r-1", "sapien-scenes", "policy,codebook", (1e-4, 3e-4), (0, 1))
    assert a.key() == b.key()
    assert a.key() != SweepSpec("r-1", "sapien-scenes", "none", (1e-4, 3e-4), (0, 1)).key()


def test_sweep_keys_stay_what_registries_hold() -> None:
    """Keys as registries hold them, so that a sweep opened there resumes: pinned when the spec moved to
    transfer.requests (d1a6f9a), and again when an adaptation's PPO schedule became its own (a sweep
    opened before that trained its trials at the source's stages, and is not resumed with others), and
    again when the adaptation's value loss became the paper's clipped one."""
    plain = SweepSpec(
        "r-1",
        "sapien-scenes",
        "policy,codebook",
        (1e-4, 3e-4),
        (0, 1),
        preset="smoke",
        overrides=("ppo.total_steps=64",),
    )
    assert plain.key() == "e0b37d4f1a1b002008984bd64afed98c5621181a59e3a123f69094ad7dc3c1bd"
    every = SweepSpec(
        "r-1",
        "sapien-scenes",
        "policy,codebook",
        (1e-4, 3e-4),
        (0, 1, 2),
        lr_seeds=(0,),
        allow_oracle=True,
        unfreeze=("backbone",),
    )
    assert every.key() == "bcf12e3f6dfec2d59c33e2d0490465691ba032765faa266ea7f05d7e2672ca85"


def test_a_sweeps_progress_is_read_from_the_registry() -> None:
    """What the progress line says, whichever process runs the trials: finished ones, and where each running one is."""
    from transfer import api
    from transfer.runs.sweeps import set_trial

    store = RunStore.open(":memory:")
    sweep = open_sweep(store, SweepSpec("r-1", "sapien-scenes", "none", (1e-4, 3e-4), (0,)))
    assert api.sweep_progress(store, sweep) == (0, "")
    lr, seed = claim_trial(store, sweep)  # type: ignore[misc]
    run = store.create_run("adapt", {}, seed=0)
    store.log_metrics(run, 12288, {"train/fps": 1.0})
    set_trial(store, sweep, lr, seed, {"run": run})
    assert api.sweep_progress(store, sweep) == (0, "lr 0.0001 seed 0 at step 12,288")
    with store.write() as db:
        db.execute("UPDATE trials SET status = 'finished' WHERE sweep = ? AND lr = ?", [sweep, lr])
    assert api.sweep_progress(store, sweep) == (1, "")
    with store.write() as db:
        db.execute("UPDATE trials SET status = 'finished' WHERE sweep = ?", [sweep])
    assert api.sweep_progress(store, sweep) == (2, "finalising: the zero-shot and test evaluations")


def test_claims_are_exclusive_and_reopening_requeues_only_dead_trials() -> None:
    store = RunStore.open(":memory:")
    spec = SweepSpec("r-1", "sapien-scenes", "none", (1e-4, 3e-4), (0, 1))
    sweep = open_sweep(store, spec)
    assert open_sweep(store, spec) == sweep  # same command, same sweep
    claimed = [claim_trial(store, sweep) for _ in range(4)]
    assert sorted(claimed) == [(1e-4, 0), (1e-4, 1), (3e-4, 0), (3e-4, 1)]
    assert claim_trial(store, sweep) is None
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    with store.write() as db:
        db.execute("UPDATE trials SET status = 'finished' WHERE lr = ? AND seed = 0", [1e-4])
        db.execute("UPDATE trials SET pid = ? WHERE lr = ? AND seed = 1", [dead.pid, 1e-4])  # its worker died
        db.execute("UPDATE trials SET status = 'crashed' WHERE lr = ? AND seed = 0", [3e-4])
    open_sweep(store, spec)
    status = {(t["lr"], t["seed"]): t["status"] for t in trials(store, sweep)}
    assert status == {(1e-4, 0): "finished", (1e-4, 1): "pending", (3e-4, 0): "pending", (3e-4, 1): "running"}
    assert sorted([claim_trial(store, sweep), claim_trial(store, sweep)]) == [(1e-4, 1), (3e-4, 0)]
    attempts = {(t["lr"], t["seed"]): t["attempts"] for t in trials(store, sweep)}
    assert attempts == {(1e-4, 0): 1, (1e-4, 1): 2, (3e-4, 0): 2, (3e-4, 1): 1}


@pytest.mark.fast
def test_parallel_trials_split_the_cores_instead_of_oversubscribing_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A new user's `transfer sweep --jobs 2` ran each trial with every core's threads (5.7x slower here)."""
    from transfer.jobs import sweep as sw

    assert [sw.trial_threads(j, 2) for j in (1, 2, 3)] == [2, 1, 1]
    assert sw.trial_threads(4, 16) == 4
    seen: list[int] = []
    monkeypatch.setattr(sw, "work", lambda db, spec, sweep: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    try:
        spec = SweepSpec("r-1", "sapien-scenes", "policy,codebook", (1e-4,), (0,))
        sw._worker("x.db", dataclasses.asdict(spec), "s-1", 1)
    finally:
        torch.set_num_threads(before)
    assert seen == [1]


def test_a_stored_evaluation_is_found_only_for_exactly_its_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    """What lets a second sweep of one source re-read the zero-shot score: a finished evaluation of
    the same run, checkpoint, domain, split, episode count and seed, by this code version."""
    from transfer.jobs import evaluation
    from transfer.jobs.evaluation import stored_eval

    monkeypatch.setattr(evaluation, "code_version", lambda: "v1-3-gabc1234")
    # what create_run records
    monkeypatch.setattr("transfer.runs.store.code_version", lambda: "v1-3-gabc1234")
    store = RunStore.open(":memory:")
    src = store.create_run("pretrain", {}, seed=0)
    config = {
        "run": src,
        "checkpoint": 64,
        "domain": "sapien-scenes",
        "split": "test",
        "episodes": 4,
        "seed": 0,
    }
    assert stored_eval(store, src, 64, "sapien-scenes", "test", 4, 0) is None
    failed = store.create_run("eval", config, 0, parent=src)
    store.fail(failed, "killed")
    assert stored_eval(store, src, 64, "sapien-scenes", "test", 4, 0) is None  # only a finished one counts
    done = store.create_run("eval", config, 0, parent=src)
    store.finish(done, {"success_rate": 0.25})
    assert stored_eval(store, src, 64, "sapien-scenes", "test", 4, 0) == done
    for other in [
        (32, "sapien-scenes", "test", 4, 0),
        (64, "pybullet-houses", "test", 4, 0),
        (64, "sapien-scenes", "val", 4, 0),
        (64, "sapien-scenes", "test", 8, 0),
        (64, "sapien-scenes", "test", 4, 1),
    ]:
        assert stored_eval(store, src, *other) is None, other
    for version in (
        "v1-3-gabc1234-dirty",
        "unknown",
    ):  # any uncommitted edit reads "-dirty": two different trees would match
        monkeypatch.setattr(evaluation, "code_version", lambda v=version: v)
        store.db.execute("UPDATE runs SET code_version = ? WHERE id = ?", [version, done])
        assert stored_eval(store, src, 64, "sapien-scenes", "test", 4, 0) is None, version
    monkeypatch.setattr(evaluation, "code_version", lambda: "v1-3-gabc1234")
    store.db.execute("UPDATE runs SET code_version = 'v0-older' WHERE id = ?", [done])
    # another code version may play them otherwise
    assert stored_eval(store, src, 64, "sapien-scenes", "test", 4, 0) is None


# --- choosing the lr on some seeds, then the others at it alone ----------------------------------


def test_lr_seeds_leave_old_sweep_keys_alone_and_must_be_a_subset_of_the_seeds() -> None:
    plain = SweepSpec(
        "r-1",
        "sapien-scenes",
        "policy,codebook",
        (1e-4, 3e-4),
        (0, 1),
        preset="smoke",
        overrides=("ppo.total_steps=64",),
    )
    # lr_seeds at its default leaves the key as it was before lr_seeds existed (re-pinned since for the
    # adaptation's own schedule and its clipped value loss, test_sweep_keys_stay_what_registries_hold).
    assert plain.key() == "e0b37d4f1a1b002008984bd64afed98c5621181a59e3a123f69094ad7dc3c1bd"
    staged = SweepSpec(
        "r-1",
        "sapien-scenes",
        "policy,codebook",
        (1e-4, 3e-4),
        (0, 1),
        preset="smoke",
        overrides=("ppo.total_steps=64",),
        lr_seeds=(0,),
    )
    assert staged.key() != plain.key()
    assert (staged.choice_seeds(), staged.later_seeds(), staged.trial_count()) == ((0,), (1,), 3)
    assert (plain.choice_seeds(), plain.later_seeds(), plain.trial_count()) == ((0, 1), (), 4)
    every = SweepSpec(
        "r-1",
        "sapien-scenes",
        "policy,codebook",
        (1e-4, 3e-4),
        (0, 1),
        preset="smoke",
        overrides=("ppo.total_steps=64",),
        lr_seeds=(1, 0),
    )
    # every seed chooses: the plain grid, which resumes
    assert every.lr_seeds == () and every.key() == plain.key()
    with pytest.raises(UserError, match=r"^--lr-seeds 5 not in --seeds 0,1; allowed: a subset of --seeds$"):
        SweepSpec("r-1", "sapien-scenes", "none", (1e-4,), (0, 1), lr_seeds=(0, 5))


def test_the_chosen_lr_counts_only_the_seeds_it_is_chosen_on() -> None:
    from transfer.jobs.sweep import chosen_lr

    spec = SweepSpec("r-1", "sapien-scenes", "none", (1e-4, 3e-4), (0, 1, 2), lr_seeds=(0,))
    rows = [
        {"lr": 1e-4, "seed": 0, "val_sr": 0.3, "val_spl": 0.1},
        {"lr": 3e-4, "seed": 0, "val_sr": 0.2, "val_spl": 0.1},
        {"lr": 1e-4, "seed": 1, "val_sr": 0.0, "val_spl": 0.0},  # the later seeds, run at the chosen lr
        {"lr": 1e-4, "seed": 2, "val_sr": 0.0, "val_spl": 0.0},
    ]
    assert best_lr(rows) == 3e-4  # all rows: 1e-4's mean is 0.1, below 3e-4's one seed
    assert chosen_lr(rows, spec) == 1e-4


def test_a_sweep_with_lr_seeds_runs_the_later_seeds_at_the_chosen_lr_only(
    source: tuple[Path, str], tmp_path: Path
) -> None:
    """Killed while its later seed runs at the chosen lr, then the same command again: that trial
    alone is rerun, and nothing of the lr choice is run twice."""
    src_db, src = source
    db = _copy(src_db, tmp_path)
    cmd = [*_sweep_cmd(db, src), "--seeds", "0,1", "--lr-seeds", "0"]  # the later --seeds wins over SMALL's
    seen = _kill_mid_sweep(
        cmd,
        db,
        ENV,
        when=lambda rows: any(t["seed"] == 1 and t["status"] == "running" and t["run"] for t in rows),
    )
    # the choice was done first
    assert sorted((t["seed"], t["status"]) for t in seen) == [
        (0, "finished"),
        (0, "finished"),
        (1, "running"),
    ]
    killed = next(t for t in seen if t["seed"] == 1)
    done = _run(cmd)
    assert done.returncode == 0, done.stderr[-3000:]
    sweep = _sweep_id(done.stdout)
    assert f"sweep {sweep}: 3 trials" in done.stdout
    rows = [t for t in _trial_rows(db) if t["sweep"] == sweep]
    assert [(t["attempts"], t["run"] != killed["run"]) for t in rows if t["seed"] == 1] == [(2, True)]
    assert _run_rows(db)[killed["run"]]["status"] == "crashed"
    # the rest is checked as for an unkilled sweep
    final, rows = (
        rows,
        [{**t, "attempts": 1} if t["seed"] == 1 else t for t in rows],
    )
    with _raw(db) as con:
        row = dict(con.execute("SELECT * FROM sweeps WHERE id = ?", [sweep]).fetchone())
    best = row["best_lr"]
    seed0 = {t["lr"]: t for t in rows if t["seed"] == 0}
    assert best == best_lr(list(seed0.values()))  # chosen on seed 0 alone
    assert sorted((t["lr"], t["seed"]) for t in rows) == sorted([(1e-4, 0), (3e-4, 0), (best, 1)])
    assert all(t["status"] == "finished" and t["attempts"] == 1 for t in rows)
    assert sorted(t["seed"] for t in rows if t["test_eval"]) == [0, 1] and all(
        t["lr"] == best for t in rows if t["test_eval"]
    )
    summary = json.loads(row["summary"])
    assert sorted(summary["zero_shot"]) == ["0", "1"] and row["status"] == "finished"
    runs_before = set(_run_rows(db))
    again = _run(cmd)  # a finished sweep is only re-read: no new trial, run or evaluation
    assert again.returncode == 0, again.stderr[-3000:]
    assert [t for t in _trial_rows(db) if t["sweep"] == sweep] == final and set(_run_rows(db)) == runs_before


def test_two_sweeps_of_one_source_share_its_zero_shot_and_stay_apart_in_the_plots(
    source: tuple[Path, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """experiment.sh's shape: one agent adapted two ways (--freeze policy,codebook, then none)."""
    for module in (
        "transfer.runs.store",
        "transfer.jobs.evaluation",
    ):  # a committed tree's version, as CI's clone has
        monkeypatch.setattr(f"{module}.code_version", lambda: "v1-3-gabc1234")
    src_db, src = source
    db = _copy(src_db, tmp_path)
    ids = []
    for freeze in ("policy,codebook", "none"):
        result = runner.invoke(
            app, ["sweep", "--from", src, "--lrs", "1e-4", *SMALL, "--freeze", freeze, "--db", str(db)]
        )
        assert result.exit_code == 0, result.output
        ids.append(_sweep_id(result.output))
    runs = _run_rows(db)
    zero_shot = [
        r
        for r in runs.values()
        if r["kind"] == "eval" and r["parent"] == src and r["config"]["split"] == "test"
    ]
    assert len(zero_shot) == 1  # the second sweep re-read the first one's
    with _raw(db) as con:
        summaries = [
            json.loads(con.execute("SELECT summary FROM sweeps WHERE id = ?", [s]).fetchone()[0]) for s in ids
        ]
    assert [x["zero_shot"] for x in summaries] == [{"0": zero_shot[0]["id"]}] * 2
    out = tmp_path / "plots"
    result = runner.invoke(
        app, ["plot", "--sweep", ids[0], "--sweep", ids[1], "--out", str(out), "--db", str(db)]
    )
    assert result.exit_code == 0, result.output
    assert sorted(json.loads((out / "codebook.json").read_text())) == [
        "EmbCLIP-Codebook, Adaptation Module {rollout=16}",
        "EmbCLIP-Codebook, Entire Model {rollout=16}",
    ]
    assert {p.name for p in out.glob("topdown-*.png")} == {f"topdown-{s}.png" for s in ids}
