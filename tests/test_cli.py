"""The `transfer` CLI: real commands on the real domain, exit codes, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from cli import app

runner = CliRunner()
COMMANDS = ["eval", "render", "house", "gap"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command: str) -> None:
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0
    assert len(result.output.strip()) > 50
    assert app.registered_commands and all(c.callback.__doc__ for c in app.registered_commands)


def test_eval_json_is_one_object() -> None:
    result = runner.invoke(
        app, ["eval", "--agent", "expert", "--episodes", "3", "--resolution", "32", "--json"]
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["metrics"]["episodes"] == 3 and data["metrics"]["success_rate"] == 1.0
    assert set(data["metrics"]) >= {
        "success_rate",
        "episode_length",
        "spl",
        "sel",
        "curvature",
        "invalid_action_pct",
        "action_histogram",
    }


def test_eval_table_names_the_metrics() -> None:
    result = runner.invoke(app, ["eval", "--agent", "random", "--episodes", "2", "--resolution", "16"])
    assert result.exit_code == 0
    for name in ("SR", "EL", "SPL", "SEL", "Curvature", "Invalid actions %", "MoveAhead"):
        assert name in result.stdout


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["eval", "--domain", "nope"], "unknown domain 'nope'; allowed: pybullet-houses"),
        (["eval", "--split", "dev"], "unknown split 'dev'; allowed: train, val, test"),
        (["eval", "--agent", "oracle"], "unknown agent 'oracle'; allowed: expert, random"),
        (["eval", "--resolution", "8"], "allowed: integers 16 to 1024"),
        (["eval", "--episodes", "0"], "episodes must be at least 1"),
        (
            ["render", "--out", "OUT", "--house", "1000"],
            "house 1000 is out of range for split 'val'; allowed: 0 to 999",
        ),
        (["house", "--out", "OUT/h.json", "--house", "-1"], "out of range"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path: Path, args: list[str], fragment: str) -> None:
    args = [str(tmp_path / a[4:]) if a.startswith("OUT") else a for a in args]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and "Traceback" not in result.output
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_render_writes_frames_and_topdown(tmp_path: Path) -> None:
    out = tmp_path / "r"
    result = runner.invoke(app, ["render", "--out", str(out), "--house", "2", "--resolution", "32"])
    assert result.exit_code == 0, result.output
    frames = sorted((out / "frames").glob("*.png"))
    assert len(frames) >= 2
    assert Image.open(frames[0]).size == (32, 32)
    top = Image.open(out / "topdown.png")
    assert top.size[0] > 300 and len(np.unique(np.asarray(top.convert("RGB")).reshape(-1, 3), axis=0)) > 20
    sheet = np.asarray(Image.open(out / "frames.png").convert("RGB"))
    # a contact sheet of several frames
    assert sheet.shape[1] > 2 * 32 and len(np.unique(sheet.reshape(-1, 3), axis=0)) > 20
    assert json.loads((out / "house.json").read_text())["rooms"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temp folder gone


def test_house_json_round_trip_and_malformed_json(tmp_path: Path) -> None:
    spec = tmp_path / "h.json"
    assert runner.invoke(app, ["house", "--out", str(spec), "--house", "4"]).exit_code == 0
    out = tmp_path / "from-json"
    result = runner.invoke(
        app, ["render", "--out", str(out), "--house-json", str(spec), "--resolution", "16"]
    )
    assert result.exit_code == 0, result.output
    assert json.loads((out / "house.json").read_text()) == json.loads(spec.read_text())
    bad = tmp_path / "bad.json"
    bad.write_text(spec.read_text().replace('"split": "val"', '"split": "holdout"'))
    result = runner.invoke(app, ["render", "--out", str(tmp_path / "never"), "--house-json", str(bad)])
    assert result.exit_code == 2 and "malformed house JSON at split" in result.stderr
    assert not (tmp_path / "never").exists()


def test_usage_errors_are_one_line_exit_2() -> None:
    """Through the real console entry (typer's own errors would otherwise draw a box)."""
    import subprocess
    import sys

    for args in (["eval", "--resolution", "abc"], ["evaluate"]):
        proc = subprocess.run(
            [sys.executable, "-c", "from cli import main; main()", *args], capture_output=True, text=True
        )
        assert proc.returncode == 2
        assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("error: ")


def test_long_errors_stay_on_one_line() -> None:
    result = runner.invoke(app, ["eval", "--goals", "Bed,Unicorn"])
    assert result.exit_code == 2
    assert (
        result.stderr.count("\n") == 1
        and "allowed: AlarmClock, Apple" in result.stderr
        and "Vase" in result.stderr
    )


def test_negative_seed_and_bad_out_paths(tmp_path: Path) -> None:
    f = tmp_path / "file.txt"
    f.write_text("keep me")
    cases = [
        (["eval", "--seed", "-1"], "seed must be at least 0"),
        (["render", "--out", str(f)], "exists and is not a folder"),
        (["render", "--out", str(f / "sub")], "is not a folder"),
        (["house", "--out", str(tmp_path)], "is a folder"),
    ]
    for args, fragment in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2 and fragment in result.stderr, (args, result.output)
    assert f.read_text() == "keep me"


def test_rerender_into_a_used_folder_leaves_no_stale_frames(tmp_path: Path) -> None:
    out = tmp_path / "r"
    counts = []
    for seed in (0, 1):
        result = runner.invoke(
            app, ["render", "--out", str(out), "--house", "2", "--seed", str(seed), "--resolution", "16"]
        )
        assert result.exit_code == 0, result.output
        counts.append(len(list((out / "frames").glob("*.png"))))
        assert f"wrote {counts[-1]} frames" in " ".join(result.stdout.split())
    assert counts[0] != counts[1]  # different episodes; each left exactly its own frames


def test_unreachable_goal_is_one_line_error(tmp_path: Path) -> None:
    """A bed shut in a closet with no door: no episode can be drawn."""
    from houses import closet_house

    house = closet_house()
    spec = tmp_path / "closet.json"
    spec.write_text(house.to_json())
    result = runner.invoke(app, ["render", "--out", str(tmp_path / "never"), "--house-json", str(spec)])
    assert result.exit_code == 2, result.output
    line = result.stderr.strip()
    assert "\n" not in line and "closet.json" in line and "reachable" in line
    assert not (tmp_path / "never").exists()


@pytest.mark.fast
def test_labels_and_run_refs_print_as_written(capsys: pytest.CaptureFixture[str]) -> None:
    """An agent label's square brackets are not rich markup, and `RUN:100:` is not an emoji code."""
    import cli

    text = "pretrained:codebook (EmbCLIP-Codebook [sem_cnn] + DAgger {lr=0.001}) from r-0d0818ee:100:"
    cli.out.print(text, soft_wrap=True)
    cli.err.print(text)
    captured = capsys.readouterr()
    assert captured.out.strip() == text and captured.err.strip() == text


def test_a_rank_failure_after_the_run_finished_does_not_offer_a_resume(tmp_path: Path) -> None:
    from cli import _rank_hint

    db = tmp_path / "runs.db"
    assert (
        _rank_hint({"id": "r-1", "status": "finished"}, 2, db)
        == f"run r-1 is finished (its results are in {db}); the failure came after it"
    )
    assert (
        _rank_hint({"id": "r-1", "status": "crashed"}, 2, db)
        == f"run r-1 is crashed: `transfer resume r-1 --nproc 2 --db {db}` continues it"
    )


def test_a_bad_export_option_is_named_before_the_registry_is_looked_for(tmp_path: Path) -> None:
    """The registry is opened once, by the command; its own options are checked first, so a bad
    --format is named as such even where no registry exists, and a missing one is then said."""
    missing = str(tmp_path / "none.db")
    bad = runner.invoke(app, ["export", "--format", "xml", "--db", missing])
    assert bad.exit_code == 2 and "unknown format 'xml'; allowed: md" in bad.stderr, bad.output
    gone = runner.invoke(app, ["export", "--format", "md", "--db", missing])
    assert gone.exit_code == 2 and f"no registry at {missing}" in gone.stderr, gone.output
    assert not (tmp_path / "none.db").exists()
