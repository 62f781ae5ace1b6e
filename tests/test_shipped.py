"""Shipped agents: `transfer ship` writes one, `pretrained:NAME` loads it with no registry that
trained it, and a tampered or unprovenanced one is refused with one line, exit 2."""

from __future__ import annotations

import hashlib
import json
import shlex
import shutil
import sqlite3
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from cli import app
from transfer.config import Config, load_config, overrides_from_defaults
from transfer.jobs.shipping import thin
from transfer.metric_names import TRAIN_SR
from transfer.report.collect import model_name
from transfer.runs.checkpoints import load_checkpoint
from transfer.runs.folders import MODEL, OPTIMIZER
from transfer.runs.shipped import ROOT_ENV, resolve_shipped
from transfer.runs.store import RunStore

runner = CliRunner()


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, int]:
    """One finished smoke pretrain (with its end-of-training val evaluation): (db, run id, step)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        db = tmp_path_factory.mktemp("trained") / "runs.db"
        result = runner.invoke(app, ["pretrain", "--preset", "smoke", "--model", "codebook", "--db", str(db)])
        assert result.exit_code == 0, result.output
    finally:
        torch.set_num_threads(before)
    (run,) = RunStore.open(db).list_runs("pretrain")
    return db, run["id"], run["summary"]["steps"]


@pytest.fixture(scope="module")
def shipped(trained: tuple[Path, str, int], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The trained run shipped as `pretrained:smoke` into a folder of the test's own."""
    db, run, _ = trained
    root = tmp_path_factory.mktemp("pretrained")
    result = runner.invoke(
        app, ["ship", "--run", run, "--name", "smoke", "--out", str(root), "--db", str(db)]
    )
    assert result.exit_code == 0, result.output
    assert "pretrained:smoke (EmbCLIP-Codebook" in result.output
    assert f"set TRANSFER_PRETRAINED={root} for pretrained:smoke" in result.output.replace("\n", "")
    return root


def _copy_root(root: Path, dst: Path) -> Path:
    shutil.copytree(root, dst)
    return dst


def _invoke(args: list[str], root: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv(ROOT_ENV, str(root))
    return runner.invoke(app, args)


def _one_line_refusal(result, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for f in fragments:
        assert f in lines[0], lines[0]


def test_ship_keeps_the_weights_and_config_and_records_the_provenance(
    trained: tuple[Path, str, int], shipped: Path
) -> None:
    db, run, step = trained
    store = RunStore.open(db)
    row = store.get(run)
    prov = json.loads((shipped / "smoke" / "provenance.json").read_text())
    assert prov["name"] == "smoke" and prov["model"] == "EmbCLIP-Codebook" and prov["source_run"] == run
    assert prov["env_steps"] == step and prov["commit"] == row["code_version"]
    val = store.get(row["summary"]["val_eval"])
    assert prov["val"] == {
        "success_rate": val["summary"]["success_rate"],
        "spl": val["summary"]["spl"],
        "episodes": 2,
    }

    source = load_checkpoint(store.latest_checkpoint(run)["path"])
    ck = load_checkpoint(shipped / "smoke" / "checkpoint")
    assert ck.step == step and ck.config == source.config and ck.optimizer_state == {}
    assert source.model_state.keys() == ck.model_state.keys()
    assert all(torch.equal(source.model_state[k], ck.model_state[k]) for k in ck.model_state)
    assert (
        prov["sha256"] == hashlib.sha256((shipped / "smoke" / "checkpoint" / MODEL).read_bytes()).hexdigest()
    )
    # Without the optimizer state the agent is the model's size, not three times it.
    assert (shipped / "smoke" / "checkpoint" / OPTIMIZER).stat().st_size < 2000

    # The recorded command rebuilds the run's config exactly.
    argv = shlex.split(prov["command"])
    assert argv[:2] == ["transfer", "pretrain"] and argv[2::2] == ["--set"] * len(argv[2::2])
    assert load_config(overrides=argv[3::2]).model_dump(mode="json") == row["config"]


@pytest.mark.fast
def test_overrides_from_defaults_rebuild_any_config() -> None:
    cfg = load_config(
        "bench",
        overrides=[
            "model.bottleneck=none",
            "domain.curriculum=[[-1.0,0.5,150000]]",
            "ppo.teacher=explorer",
            "ppo.lr=1e-4",
            "model.codebook_temperature=0.03",
        ],
    ).model_dump(mode="json")
    got = overrides_from_defaults(cfg)
    assert (
        "model.bottleneck=none" in got
        and "ppo.teacher=explorer" in got
        and "domain.curriculum=[[-1.0, 0.5, 150000]]" in got
    )
    assert load_config(overrides=got).model_dump(mode="json") == cfg
    assert overrides_from_defaults(Config().model_dump(mode="json")) == []


def test_a_shipped_agent_evaluates_and_adapts_by_name_in_a_new_registry(
    shipped: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "fresh.db"
    listed = _invoke(["shipped"], shipped, monkeypatch)
    assert listed.exit_code == 0 and "pretrained:smoke" in listed.output and "ok" in listed.output, (
        listed.output
    )

    first = _invoke(
        ["eval", "--run", "pretrained:smoke", "--episodes", "2", "--db", str(db)], shipped, monkeypatch
    )
    assert first.exit_code == 0, first.output
    again = _invoke(
        ["eval", "--run", "pretrained:smoke", "--episodes", "2", "--db", str(db)], shipped, monkeypatch
    )
    assert again.exit_code == 0, again.output
    store = RunStore.open(db)
    (imported,) = store.list_runs("pretrain")  # imported once, found again the second time
    assert imported["status"] == "finished" and imported["summary"]["shipped"]["name"] == "smoke"
    # The registry keeps its own copy: the run's weights stay what they were if the shipped folder moves or changes.
    (ck,) = store.checkpoints(imported["id"])
    assert (
        Path(ck["path"]).parent == (tmp_path / "checkpoints" / imported["id"]).resolve()
        and ck["step"] == imported["summary"]["steps"]
    )
    assert (Path(ck["path"]) / MODEL).read_bytes() == (shipped / "smoke" / "checkpoint" / MODEL).read_bytes()
    assert (
        imported["code_version"] == json.loads((shipped / "smoke" / "provenance.json").read_text())["commit"]
    )
    evals = store.list_runs("eval")
    assert len(evals) == 2 and {e["parent"] for e in evals} == {imported["id"]}
    assert evals[0]["summary"]["success_rate"] == evals[1]["summary"]["success_rate"]

    from transfer import api

    plan = api.plan_adaptation(
        RunStore.open(db),
        api.AdaptRequest("pretrained:smoke", "sapien-scenes", "policy,codebook", preset="smoke"),
    )
    assert (
        plan.source == imported["id"]
        and plan.cfg.adapt is not None
        and plan.cfg.adapt.source == imported["id"]
    )
    assert len(RunStore.open(db).list_runs("pretrain")) == 1


def test_the_sweep_names_the_imported_run_not_the_alias(
    shipped: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """run_sweep resolves `pretrained:NAME` before the sweep exists: its row, key and trials name the run."""
    from transfer.jobs import sweep as sw
    from transfer.runs.sweeps import sweep_row

    monkeypatch.setenv(ROOT_ENV, str(shipped))
    monkeypatch.setattr(sw, "work", lambda store, spec, sweep: 0)  # the trials themselves are test_sweep.py's
    monkeypatch.setattr(sw, "_finish", lambda store, spec, sweep, wait_s: sw.SweepResult(sweep, None))
    db = tmp_path / "runs.db"
    spec = sw.SweepSpec(
        source="pretrained:smoke",
        domain="sapien-scenes",
        freeze="policy,codebook",
        lrs=(1e-4,),
        seeds=(0,),
        preset="smoke",
    )
    result = sw.run_sweep(RunStore.open(db), spec)
    store = RunStore.open(db)
    (imported,) = store.list_runs("pretrain")
    row = sweep_row(store, result.sweep)
    assert row["config"]["source"] == imported["id"]
    again = sw.run_sweep(
        RunStore.open(db), spec
    )  # the same command finds the same sweep and the same imported run
    assert again.sweep == result.sweep and len(RunStore.open(db).list_runs("pretrain")) == 1


def test_replacing_a_shipped_agent_keeps_the_runs_made_from_the_old_one(
    trained: tuple[Path, str, int], shipped: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db, run, _ = trained
    root = _copy_root(shipped, tmp_path / "pretrained")
    fresh = tmp_path / "fresh.db"
    assert (
        _invoke(
            ["eval", "--run", "pretrained:smoke", "--episodes", "1", "--db", str(fresh)], root, monkeypatch
        ).exit_code
        == 0
    )
    (old,) = RunStore.open(fresh).list_runs("pretrain")
    old_bytes = (Path(RunStore.open(fresh).checkpoints(old["id"])[0]["path"]) / MODEL).read_bytes()

    # Ship another agent under the same name (the same run's weights, changed): a new sha256, a new run.
    result = runner.invoke(
        app, ["ship", "--run", run, "--name", "smoke", "--out", str(root), "--db", str(db), "--replace"]
    )
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in root.iterdir()) == ["smoke"]  # no temporary or old folder left
    _tamper_weights(root)
    _rehash_meta(root)
    prov_path = root / "smoke" / "provenance.json"
    prov = json.loads(prov_path.read_text())
    prov["sha256"] = hashlib.sha256((root / "smoke" / "checkpoint" / MODEL).read_bytes()).hexdigest()
    prov_path.write_text(json.dumps(prov))  # a re-release, as `ship` would have written it
    assert (
        _invoke(
            ["eval", "--run", "pretrained:smoke", "--episodes", "1", "--db", str(fresh)], root, monkeypatch
        ).exit_code
        == 0
    )
    store = RunStore.open(fresh)
    runs = store.list_runs("pretrain")
    assert len(runs) == 2 and runs[0]["id"] == old["id"]
    assert (
        Path(store.checkpoints(old["id"])[0]["path"]) / MODEL
    ).read_bytes() == old_bytes  # the old run's weights are its own

    # The shipped folder moved away: runs already imported keep working from the registry's copy.
    shutil.rmtree(root / "smoke")
    assert (
        _invoke(
            ["eval", "--run", old["id"], "--episodes", "1", "--db", str(fresh)], root, monkeypatch
        ).exit_code
        == 0
    )


def _tamper_weights(root: Path) -> None:
    path = root / "smoke" / "checkpoint" / MODEL
    state = load_file(str(path))
    name = next(iter(state))
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF  # the last byte of the last tensor's data
    path.write_bytes(bytes(data))
    assert name  # a real safetensors file was changed


def _rehash_meta(root: Path) -> None:
    """What a careful tamperer does: make meta.json agree with the changed file."""
    ck = root / "smoke" / "checkpoint"
    meta = json.loads((ck / "meta.json").read_text())
    meta["sha256"][MODEL] = hashlib.sha256((ck / MODEL).read_bytes()).hexdigest()
    (ck / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize(
    ("damage", "fragments"),
    [
        (_tamper_weights, ("pretrained:smoke: refused", "does not match its sha256")),
        (
            lambda r: (_tamper_weights(r), _rehash_meta(r)),
            ("pretrained:smoke: refused", "does not match the sha256 in its provenance"),
        ),
        (lambda r: (r / "smoke" / "provenance.json").unlink(), ("refused", "provenance.json is missing")),
        (
            lambda r: (r / "smoke" / "provenance.json").write_text(
                json.dumps(
                    {
                        k: v
                        for k, v in json.loads((r / "smoke" / "provenance.json").read_text()).items()
                        if k != "commit"
                    }
                )
            ),
            ("refused", "commit: Field required"),
        ),
    ],
    ids=["weights", "weights-and-meta", "no-provenance", "provenance-without-commit"],
)
def test_a_tampered_or_unprovenanced_agent_is_refused(
    shipped: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage, fragments
) -> None:
    root = _copy_root(shipped, tmp_path / "pretrained")
    damage(root)
    db = tmp_path / "runs.db"
    for args in (
        ["eval", "--run", "pretrained:smoke", "--episodes", "1"],
        ["adapt", "--from", "pretrained:smoke", "--preset", "smoke"],
    ):
        _one_line_refusal(_invoke([*args, "--db", str(db)], root, monkeypatch), *fragments)
    if db.exists():
        with sqlite3.connect(db) as con:
            assert con.execute("SELECT COUNT(*) FROM runs").fetchone()[0] == 0  # nothing half-written
    assert "refused" in _invoke(["shipped"], root, monkeypatch).output


def test_unknown_names_and_bad_ship_requests_are_one_line_errors(
    trained: tuple[Path, str, int], shipped: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db, run, step = trained
    _one_line_refusal(
        _invoke(["eval", "--run", "pretrained:nope", "--db", str(tmp_path / "a.db")], shipped, monkeypatch),
        "no such shipped agent",
        "allowed: pretrained:smoke",
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    _one_line_refusal(
        _invoke(["adapt", "--from", "pretrained:nope", "--db", str(tmp_path / "a.db")], empty, monkeypatch),
        "none ships in",
    )
    ship = ["ship", "--run", run, "--db", str(db), "--out", str(shipped)]
    _one_line_refusal(runner.invoke(app, [*ship, "--name", "Bad Name"]), "allowed: lower-case letters")
    _one_line_refusal(runner.invoke(app, [*ship, "--name", "smoke"]), "exists; pass --replace")
    _one_line_refusal(
        runner.invoke(app, [*ship, "--name", "other", "--run", f"{run}:1"]), "no checkpoint at step 1"
    )
    assert sorted(p.name for p in shipped.iterdir()) == ["smoke"]  # nothing half-written


def test_a_run_without_a_val_evaluation_or_on_the_oracle_is_not_shipped(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    for model, extra in (
        ("codebook", ["--set", "run.eval_episodes=0"]),
        ("baseline", ["--set", "model.backbone=semantic_oracle"]),
    ):
        result = runner.invoke(
            app,
            [
                "pretrain",
                "--preset",
                "smoke",
                "--model",
                model,
                "--set",
                "ppo.total_steps=64",
                *extra,
                "--db",
                str(db),
            ],
        )
        assert result.exit_code == 0, result.output
    no_val, oracle = (r["id"] for r in RunStore.open(db).list_runs("pretrain"))
    out = tmp_path / "pretrained"
    _one_line_refusal(
        runner.invoke(app, ["ship", "--run", no_val, "--name", "a", "--out", str(out), "--db", str(db)]),
        "no val evaluation",
        "transfer eval --run",
    )
    _one_line_refusal(
        runner.invoke(app, ["ship", "--run", oracle, "--name", "b", "--out", str(out), "--db", str(db)]),
        "privileged perception",
    )
    assert not out.exists() or not any(out.iterdir())


def test_a_long_curve_ships_thinned_with_its_ends() -> None:
    points = [(i * 10, i / 1000) for i in range(1001)]
    got = thin(points, 200)
    assert len(got) == 200 and got[0] == points[0] and got[-1] == points[-1]
    assert [s for s, _ in got] == sorted({s for s, _ in got})  # in order, no point twice
    assert thin(points[:5], 200) == points[:5]
    with pytest.raises(ValueError, match="at least 2"):
        thin(points, 1)


def test_a_branched_run_ships_with_the_stages_it_was_branched_from(
    trained: tuple[Path, str, int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A branch of the trained run's first checkpoint ships with that run as a stage: its command,
    commit and the step the branch began from; the curve is the trained run's up to that step,
    then the branch's own."""
    db, parent, _ = trained
    copy = tmp_path / "runs.db"
    with sqlite3.connect(db) as src, sqlite3.connect(copy) as dst:
        src.backup(dst)  # the module's registry stays as the other tests expect it
    store = RunStore.open(copy)
    began = store.checkpoints(parent)[0]["step"]
    result = runner.invoke(
        app,
        [
            "pretrain",
            "--preset",
            "smoke",
            "--model",
            "codebook",
            "--set",
            "ppo.total_steps=384",
            "--set",
            "ppo.lr=0.0005",
        ]
        + ["--branch", f"{parent}:{began}", "--db", str(copy)],
    )
    assert result.exit_code == 0, result.output
    (branch,) = [r["id"] for r in store.list_runs("pretrain") if r["parent"] == parent]
    root = tmp_path / "pretrained"
    shipped = runner.invoke(
        app, ["ship", "--run", branch, "--name", "branched", "--out", str(root), "--db", str(copy)]
    )
    assert shipped.exit_code == 0, shipped.output
    prov = json.loads((root / "branched" / "provenance.json").read_text())
    (stage,) = prov["branched_from"]
    # Its name in tables carries the lineage's lr: the parent's until the branch, then its own.
    assert (
        store.get(parent)["config"]["ppo"]["lr"] != 0.0005 and f"lr_schedule={began}:0.0005" in prov["model"]
    )
    assert store.get(branch)["parent_step"] == began  # recorded when the branch was made
    assert (
        stage["run"] == parent
        and stage["until_step"] == began
        and stage["commit"] == store.get(parent)["code_version"]
    )
    assert "--branch" not in stage["command"] and prov["command"].endswith(f"--branch {parent}:{began}")
    argv = shlex.split(prov["command"])
    assert (
        argv[2:-2:2] == ["--set"] * len(argv[2:-2:2])
        and load_config(overrides=argv[3:-2:2]).model_dump(mode="json") == store.get(branch)["config"]
    )
    own = [(m["step"], m["value"]) for m in store.metrics(branch, TRAIN_SR)]
    earlier = [(m["step"], m["value"]) for m in store.metrics(parent, TRAIN_SR) if m["step"] <= began]
    assert [tuple(p) for p in prov["curve"]] == earlier + own and earlier and own
    monkeypatch.setenv(ROOT_ENV, str(root))
    listed = runner.invoke(app, ["shipped"])
    assert listed.exit_code == 0 and "pretrained:branched" in listed.output and ": ok" in listed.output

    # Imported into a new registry, the agent cannot be branched (it has no trainer state), and
    # shipped again it keeps its stages and command.
    other = tmp_path / "other.db"
    imported = resolve_shipped(RunStore.open(other), "pretrained:branched")
    refused = runner.invoke(
        app,
        [
            "pretrain",
            "--preset",
            "smoke",
            "--model",
            "codebook",
            "--set",
            "ppo.total_steps=512",
            "--branch",
            imported,
            "--db",
            str(other),
        ],
    )
    _one_line_refusal(
        refused, f"--branch {imported}: the imported shipped agent pretrained:branched has no trainer state"
    )
    assert [r["id"] for r in RunStore.open(other).list_runs("pretrain")] == [imported]
    scored = runner.invoke(app, ["eval", "--run", imported, "--episodes", "2", "--db", str(other)])
    assert scored.exit_code == 0, scored.output
    again = runner.invoke(
        app, ["ship", "--run", imported, "--name", "again", "--out", str(root), "--db", str(other)]
    )
    assert again.exit_code == 0, again.output
    reshipped = json.loads((root / "again" / "provenance.json").read_text())
    assert reshipped["branched_from"] == prov["branched_from"] and reshipped["command"] == prov["command"]
    # the import keeps the lineage's name
    assert reshipped["model"] == prov["model"] == model_name(RunStore.open(other), imported)


@pytest.mark.fast
def test_the_agents_in_the_package_pass_their_checks(monkeypatch: pytest.MonkeyPatch) -> None:
    """The 450k pair `make demo` adapts and the 2M pair the experiment adapts ship in
    transfer/pretrained/ and load: hashes, step and config as their provenance says, each the model
    its name says, scored on 200 val episodes."""
    monkeypatch.delenv(ROOT_ENV, raising=False)
    from transfer.runs.shipped import read_shipped

    agents = {"baseline": "none", "codebook": "codebook", "baseline-2m": "none", "codebook-2m": "codebook"}
    provs = {}
    for name, bottleneck in agents.items():
        prov, _, step, config = read_shipped(f"pretrained:{name}")
        assert prov.name == name and step == prov.env_steps and config["model"]["bottleneck"] == bottleneck
        assert prov.val.episodes >= 200
        provs[name] = prov
    # EmbCLIP at 2M is the bench preset's one command; the codebook agent a chain of two branches.
    assert not provs["baseline-2m"].branched_from and "--preset" not in provs["baseline-2m"].command
    assert (
        provs["baseline-2m"].command.startswith("transfer pretrain ")
        and "--set model.bottleneck=none" in provs["baseline-2m"].command
    )
    assert (
        provs["codebook-2m"].branched_from
        and provs["baseline"].branched_from
        and provs["codebook"].branched_from
    )
    # the same budget, to one rollout
    assert abs(provs["baseline-2m"].env_steps - provs["codebook-2m"].env_steps) < 4096


def test_an_agent_ships_with_a_packaged_weights_file_but_not_with_one_from_elsewhere(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run on `transfer/weights/X` ships, and its shipped agent loads from any directory; the same
    file spelled absolute, or a file outside the package, does not ship (it would not be found elsewhere)."""
    from transfer.config import SEG_CNN_WEIGHTS

    monkeypatch.chdir(tmp_path)  # not the repository: the packaged name must still find the package's file
    elsewhere = shutil.copy(SEG_CNN_WEIGHTS, tmp_path / "mine.safetensors")
    db, out = tmp_path / "runs.db", tmp_path / "pretrained"
    for weights in ("transfer/weights/seg_cnn.safetensors", str(SEG_CNN_WEIGHTS), str(elsewhere)):
        args = [
            "--set",
            "model.backbone=seg_cnn",
            "--set",
            f"model.backbone_weights={weights}",
            "--set",
            "run.eval_episodes=1",
        ]
        result = runner.invoke(
            app, ["pretrain", "--preset", "smoke", "--set", "ppo.total_steps=64", *args, "--db", str(db)]
        )
        assert result.exit_code == 0, result.output
    packaged, absolute, other = (
        r["id"] for r in sorted(RunStore.open(db).list_runs("pretrain"), key=lambda r: r["started"])
    )
    ship = ["ship", "--out", str(out), "--db", str(db)]
    for run, name in ((absolute, "b"), (other, "c")):
        _one_line_refusal(
            runner.invoke(app, [*ship, "--run", run, "--name", name]),
            "a file that does not ship",
            "transfer/weights/NAME.safetensors",
        )
    assert not out.exists() or not any(out.iterdir())
    assert runner.invoke(app, [*ship, "--run", packaged, "--name", "a"]).exit_code == 0
    elsewhere_dir = tmp_path / "elsewhere"
    elsewhere_dir.mkdir()
    monkeypatch.chdir(elsewhere_dir)
    result = _invoke(
        ["eval", "--run", "pretrained:a", "--episodes", "1", "--db", str(tmp_path / "fresh.db")],
        out,
        monkeypatch,
    )
    assert result.exit_code == 0, result.output
