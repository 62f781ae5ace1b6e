"""Every benchmark's --smoke mode runs and prints its JSON, so that benchmarks cannot rot.

Timings are not asserted (the machine is noisy); each script's own output keys are. The scripts
run in this process, as tests/script_runner.py says why; the research probes that once sat beside
them are tested in tests/test_probes.py."""

from __future__ import annotations

from pathlib import Path

import pytest
from script_runner import run_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.name for p in (ROOT / "benchmarks").glob("*.py"))


# make bench's entry point; torchrun starts its own processes anyway
SUBPROCESS = {
    "env_throughput.py",
    "ddppo_throughput.py",
}


def _run(script: str, *args: str, cwd: Path) -> dict:
    return run_script(ROOT / "benchmarks" / script, *args, cwd=cwd, in_subprocess=script in SUBPROCESS)


def test_every_benchmark_script_has_a_smoke_mode() -> None:
    for name in SCRIPTS:
        assert '"--smoke"' in (ROOT / "benchmarks" / name).read_text(), name


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_benchmark_smoke_run_prints_json(script: str, tmp_path: Path) -> None:
    extra = ["--json"] if script == "env_throughput.py" else []
    out = _run(script, *extra, cwd=tmp_path)
    assert isinstance(out, dict) and out


def test_the_throughput_benchmark_times_a_recipe_beside_the_base_config(tmp_path: Path) -> None:
    out = _run(
        "train_throughput.py",
        "--recipe",
        "ppo.imitation_steps=100000",
        "--recipe",
        "ppo.teacher=explorer",
        cwd=tmp_path,
    )
    assert out["recipe"] == ["ppo.imitation_steps=100000", "ppo.teacher=explorer"]
    (base,), (recipe,), (ratio,) = (
        out["base_train_steps_per_s"],
        out["recipe_train_steps_per_s"],
        out["recipe_cost_per_step_over_base"],
    )
    assert base > 0 and recipe > 0 and ratio == pytest.approx(base / recipe, rel=1e-2)
