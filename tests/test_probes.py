"""Every research probe's --smoke mode runs and prints its JSON, so that the probes of probes/
cannot rot; and the functions that users' commands rely on (val_curve's lineage and legend,
paired_evals' pooling, episode_endings' counts, feature_probe's weights and tables) do what they
say. The scripts run in this process, as tests/script_runner.py says why."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest
from script_runner import run_script

from transfer.config import load_config
from transfer.jobs.evaluation import load_run_policy, record_eval
from transfer.jobs.training import pretrain
from transfer.runs.store import RunStore

ROOT = Path(__file__).resolve().parents[1]
# registry_refs: a helper module
SCRIPTS = sorted(p.name for p in (ROOT / "probes").glob("*.py") if p.name != "registry_refs.py")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    db = tmp_path_factory.mktemp("bench") / "runs.db"
    run = pretrain(load_config("smoke", overrides=["run.eval_episodes=0"]), RunStore.open(db))
    return db, run


def _run(script: str, *args: str, cwd: Path) -> dict:
    return run_script(ROOT / "probes" / script, *args, cwd=cwd)


def test_every_probe_script_has_a_smoke_mode() -> None:
    for name in SCRIPTS:
        assert '"--smoke"' in (ROOT / "probes" / name).read_text(), name


@pytest.mark.parametrize(
    "script", [s for s in SCRIPTS if s not in ("stop_diagnosis.py", "val_curve.py", "learning_curve.py")]
)
def test_a_probe_smoke_run_prints_json(script: str, tmp_path: Path) -> None:
    out = _run(script, cwd=tmp_path)
    assert isinstance(out, dict) and out


def test_the_registry_probes_smoke_on_a_trained_run(smoke_run: tuple[Path, str], tmp_path: Path) -> None:
    db, run = smoke_run
    diag = _run("stop_diagnosis.py", "--db", str(db), "--run", run, cwd=tmp_path)
    assert diag
    curve = _run("val_curve.py", "--runs", f"{db}#{run}", "--out", str(tmp_path / "vc"), cwd=tmp_path)
    assert Path(curve["png"]).exists() and curve["curves"]
    again = _run(
        "val_curve.py",
        "--runs",
        f"{db}#{run}",
        "--lineage",
        "--scored-only",
        "--out",
        str(tmp_path / "vc2"),
        cwd=tmp_path,
    )
    assert again["curves"][0]["points"] == curve["curves"][0]["points"]  # read back, none played again
    lc = _run(
        "learning_curve.py",
        "--runs",
        f"{db}#{run}",
        "--out",
        str(tmp_path / "lc"),
        "--db",
        str(tmp_path / "lc.db"),
        cwd=tmp_path,
    )
    assert Path(lc["png"]).exists() and lc["runs"][0]["run"] == run


def test_transfer_curve_scores_each_checkpoint_once_and_refuses_bad_input(
    smoke_run: tuple[Path, str], tmp_path: Path
) -> None:
    """The command is the probe's curve on one registry: every checkpoint a point, on the val manifest,
    read back (not played again) the second time; bad input is one line and exit 2, nothing written."""
    from typer.testing import CliRunner

    from cli import app

    db, run = smoke_run
    runner = CliRunner()
    base = ["curve", "--runs", run, "--episodes", "2", "--db", str(db)]
    first = runner.invoke(app, [*base, "--out", str(tmp_path / "c1")])
    assert first.exit_code == 0, first.output
    doc = json.loads((tmp_path / "c1.json").read_text())
    (c,) = doc["curves"]
    steps = [ck["step"] for ck in RunStore.open(db).checkpoints(run)]
    assert [p["checkpoint"] for p in c["points"]] == steps and Path(doc["png"]).stat().st_size > 10_000
    evals = len(RunStore.open(db).list_runs("eval"))
    again = runner.invoke(app, [*base, "--scored-only", "--out", str(tmp_path / "c2")])
    assert again.exit_code == 0, again.output
    assert json.loads((tmp_path / "c2.json").read_text())["curves"][0]["points"] == c["points"]
    assert len(RunStore.open(db).list_runs("eval")) == evals  # read back, none played again
    for args, says in (
        (["--runs", " , "], "--runs is empty"),
        (["--runs", run, "--every", "0"], "--every must be at least 1"),
        (["--runs", "r-nope"], "no run 'r-nope'"),
        (["--runs", RunStore.open(db).list_runs("eval")[0]["id"]], "allowed: pretrain or adapt runs"),
    ):
        bad = runner.invoke(app, ["curve", *args, "--db", str(db), "--out", str(tmp_path / "bad")])
        assert bad.exit_code == 2 and says in bad.stderr and "Traceback" not in bad.output, bad.output
    assert not list(tmp_path.glob("bad*"))


def test_val_curve_follows_a_branch_back_to_where_it_began(tmp_path: Path) -> None:
    """A chain of three pretrain runs: the middle one records where it began (20), the last one
    predates that record and is placed by its first logged step (60, where the middle one also
    saved a checkpoint: the branch began before it, at 40). Each run's curve is its ancestors'
    checkpoints up to where the next began, then its own; an eval run and a branch that says
    nothing of where it began are followed no further."""
    from transfer.jobs.curves import lineage

    store = RunStore.open(tmp_path / "runs.db")
    first = store.create_run("pretrain", {}, 0)
    middle = store.create_run("pretrain", {}, 0, parent=first, parent_step=20)
    last = store.create_run("pretrain", {}, 0, parent=middle)
    for run, steps in ((first, (10, 20, 30)), (middle, (40, 60)), (last, (80, 100))):
        for step in steps:
            store.add_checkpoint(run, step, tmp_path / f"{run}-{step}", {})
    # not read: the middle run says where it began
    store.log_metrics(middle, 50, {"train/episode_length": 5.0})
    store.log_metrics(last, 60, {"train/episode_length": 5.0})
    store.log_metrics(last, 70, {"train/episode_length": 6.0})
    assert lineage(store, last) == [(first, 10), (first, 20), (middle, 40), (last, 80), (last, 100)]
    assert lineage(store, middle) == [(first, 10), (first, 20), (middle, 40), (middle, 60)]
    assert lineage(store, first) == [(first, 10), (first, 20), (first, 30)]
    silent = store.create_run("pretrain", {}, 0, parent=first)  # neither a recorded step nor a metric
    store.add_checkpoint(silent, 40, tmp_path / "s", {})
    assert lineage(store, silent) == [(silent, 40)]
    evaluation = store.create_run("eval", {}, 0, parent=last)
    store.add_checkpoint(evaluation, 100, tmp_path / "e", {})
    assert lineage(store, evaluation) == [(evaluation, 100)]


def test_the_feature_probe_reads_a_weights_file_named_after_its_backbone(tmp_path: Path) -> None:
    """`--backbones sem_cnn=FILE` probes FILE, not the shipped weights: a missing FILE is refused by name."""
    from transfer.learn.backbones import BackboneError, make_backbone

    probe = runpy.run_path(str(ROOT / "probes" / "feature_probe.py"))
    cfg = probe["backbone_config"]("sem_cnn=" + str(tmp_path / "other.safetensors"))
    assert (cfg.backbone, cfg.backbone_weights) == ("sem_cnn", tmp_path / "other.safetensors")
    assert probe["backbone_config"]("random_cnn").backbone_weights is None
    with pytest.raises(BackboneError, match="other.safetensors"):
        make_backbone(cfg, 64)


def test_the_feature_probe_prints_its_json_as_tables() -> None:
    """`--table FILE` lays a printed result out as markdown: a row an encoder, a column a setting, then per goal."""
    probe = runpy.run_path(str(ROOT / "probes" / "feature_probe.py"))
    one = lambda b, acc, goals: {"backbone": b, "val_balanced_accuracy": acc, "per_goal": goals}
    result = {
        "settings": [
            {
                "fit": "a",
                "score": "a",
                "probes": [
                    one("random_cnn", 0.6, {"Bed": {"balanced_accuracy": 0.7, "frames": 9}}),
                    one("sem_cnn=w/x.safetensors", 0.8, {}),
                ],
            },
            {
                "fit": "a",
                "score": "b",
                "probes": [one("random_cnn", 0.55, {"Bed": {"balanced_accuracy": 0.5, "frames": 4}})],
            },
        ]
    }
    text = probe["markdown"](result)
    assert "| random_cnn | 0.600 | 0.550 |" in text and "| sem_cnn (x) | 0.800 | n/a |" in text
    assert "| Bed | 9 | 0.700 | n/a |" in text and "| Bed | 4 | 0.500 | n/a |" in text


def _evals(smoke_run: tuple[Path, str], episodes: int, seeds: tuple[int, ...]) -> list[str]:
    """Eval runs of the smoke run's checkpoint on its val manifest, one per seed."""
    db, run = smoke_run
    store = RunStore.open(db)
    policy, cfg, step = load_run_policy(store, run)
    return [
        record_eval(
            store, run, step, policy, cfg.domain.name, "val", episodes, cfg.domain.resolution, seed, workers=1
        )[0]
        for seed in seeds
    ]


def _script(name: str, monkeypatch: pytest.MonkeyPatch) -> dict:
    """A probe script's functions, its folder on sys.path for its helper module, as `python SCRIPT` finds it."""
    monkeypatch.syspath_prepend(str(ROOT / "probes"))
    return runpy.run_path(str(ROOT / "probes" / name))


def test_episode_endings_count_successes_failed_stops_and_the_step_limit(
    smoke_run: tuple[Path, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert _run("episode_endings.py", cwd=tmp_path)["smoke"] == {
        "episodes": 3,
        "success": 1,
        "failed_done": 1,
        "step_limit": 1,
        "failed_done_mean_length": 12.0,
    }
    db = smoke_run[0]
    (eval_run,) = _evals(smoke_run, 4, (0,))
    got = _script("episode_endings.py", monkeypatch)["run_endings"](db, eval_run)
    eps = RunStore.open(db).episodes(eval_run)
    limit = got["max_steps"]
    assert limit == 500 and got["episodes"] == len(eps) == 4
    assert got["success"] + got["failed_done"] + got["step_limit"] == 4
    assert got["failed_done"] == sum(not e["success"] and e["length"] < limit for e in eps)


def test_paired_evals_pools_seeds_into_the_tables_paired_difference(
    smoke_run: tuple[Path, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """An agent against itself, two seeds: each seed's pair agrees everywhere and every pooled
    difference is exactly 0; sides of different lengths are refused."""
    script = _script("paired_evals.py", monkeypatch)
    refs = [(smoke_run[0], e) for e in _evals(smoke_run, 3, (0, 1))]
    got = script["paired_runs"](refs, refs)
    assert [(s["episodes"], s["only_a"], s["only_b"]) for s in got["seeds"]] == [(3, 0, 0), (3, 0, 0)]
    assert all(v == {"mean": 0.0, "lo": 0.0, "hi": 0.0} for v in got["b_minus_a"].values())
    assert script["paired_runs"](refs[:1], refs[:1])["episodes"] == 3
    with pytest.raises(SystemExit, match="--a names 2 eval runs and --b 1"):
        script["paired_runs"](refs, refs[:1])


def test_val_curve_draws_one_mean_line_per_label_and_names_what_all_share_once(tmp_path: Path) -> None:
    from transfer.report.curves import legend_names, plot_curves

    rest = " [sem_cnn] {lr=0.001}"

    def curve(run: str, model: str, part: str, srs: list[float]) -> dict:
        points = [{"step": 1000 * i, "success_rate": v, "spl": v / 2} for i, v in enumerate(srs)]
        return {
            "run": run,
            "lineage": [run],
            "label": f"{model}, {part}",
            "model": model,
            "part": part,
            "what": "sapien-scenes adaptation",
            "episodes": 50,
            "points": points,
        }

    curves = [
        curve("r-1", "EmbCLIP" + rest, "Adaptation Module", [0.1, 0.2]),
        curve("r-2", "EmbCLIP" + rest, "Adaptation Module", [0.1, 0.3]),
        curve("r-3", "EmbCLIP-Codebook" + rest, "Entire Model", [0.2, 0.4]),
    ]
    names, shared = legend_names(curves)
    assert shared == rest.strip()
    assert names == {
        f"EmbCLIP{rest}, Adaptation Module": "EmbCLIP, Adaptation Module",
        f"EmbCLIP-Codebook{rest}, Entire Model": "EmbCLIP-Codebook, Entire Model",
    }
    other = curve("r-4", "EmbCLIP [seg_cnn]", "Entire Model", [0.1])
    names, shared = legend_names([*curves, other])
    # nothing shared by all: every label whole
    assert shared is None and names[other["label"]] == other["label"]
    png = plot_curves(curves, tmp_path / "vc.png", None)
    assert png.stat().st_size > 10_000
