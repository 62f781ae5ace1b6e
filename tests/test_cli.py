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
COMMANDS = ["eval", "render", "house"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command: str) -> None:
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0
    assert len(result.output.strip()) > 50
    assert app.registered_commands and all(c.callback.__doc__ for c in app.registered_commands)


def test_eval_json_is_one_object() -> None:
    result = runner.invoke(app, ["eval", "--agent", "expert", "--episodes", "3", "--resolution", "32", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["metrics"]["episodes"] == 3 and data["metrics"]["success_rate"] == 1.0
    assert set(data["metrics"]) >= {"success_rate", "episode_length", "spl", "sel", "curvature", "invalid_action_pct", "action_histogram"}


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
        (["render", "--out", "OUT", "--house", "1000"], "house 1000 is out of range for split 'val'; allowed: 0 to 999"),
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
    assert (out / "frames.png").exists() and (out / "house.json").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temp folder gone


def test_house_json_round_trip_and_malformed_json(tmp_path: Path) -> None:
    spec = tmp_path / "h.json"
    assert runner.invoke(app, ["house", "--out", str(spec), "--house", "4"]).exit_code == 0
    out = tmp_path / "from-json"
    result = runner.invoke(app, ["render", "--out", str(out), "--house-json", str(spec), "--resolution", "16"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "house.json").read_text()) == json.loads(spec.read_text())
    bad = tmp_path / "bad.json"
    bad.write_text(spec.read_text().replace('"split": "val"', '"split": "holdout"'))
    result = runner.invoke(app, ["render", "--out", str(tmp_path / "never"), "--house-json", str(bad)])
    assert result.exit_code == 2 and "malformed house JSON at split" in result.stderr
    assert not (tmp_path / "never").exists()
