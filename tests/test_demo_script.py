"""scripts/demo.sh's choice of agents, with a stand-in `transfer` that logs each command: the
shipped agents where both ship, else (or with FROM_SCRATCH=1) a pretrain of each model first."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FAKE = """#!/usr/bin/env bash
echo "$*" >> "$LOG"
case "$1" in
  shipped) printf '%b' "$SHIPPED" ;;
  runs) echo "[]" ;;
  sweep) echo "sweep s-0000000$(wc -l < "$LOG"): 2 trials" ;;
esac
"""


def _demo(tmp_path: Path, shipped: str, from_scratch: str | None = None) -> list[str]:
    fake = tmp_path / "transfer"
    fake.write_text(FAKE)
    fake.chmod(0o755)
    log = tmp_path / "log"
    env = {**os.environ, "TRANSFER": str(fake), "LOG": str(log), "SHIPPED": shipped, "DEMO_OUT": str(tmp_path / "out")}
    if from_scratch is not None:
        env["FROM_SCRATCH"] = from_scratch
    done = subprocess.run(["bash", "scripts/demo.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return [line.split()[0] + (" " + line.split()[line.split().index("--from") + 1] if "--from" in line else "") for line in log.read_text().splitlines()]


BOTH = "pretrained:baseline: EmbCLIP, 2000000 env steps: ok\\npretrained:codebook: EmbCLIP-Codebook, 2000000 env steps: ok\\n"


def test_the_demo_adapts_the_shipped_agents_where_both_ship(tmp_path: Path) -> None:
    calls = _demo(tmp_path, BOTH)
    assert "pretrain" not in calls
    assert [c for c in calls if c.startswith("sweep")] == ["sweep pretrained:baseline", "sweep pretrained:codebook"]
    assert calls.count("export") == 4 and calls[-1] == "plot"


@pytest.mark.parametrize(
    "shipped, from_scratch",
    [
        (BOTH, "1"),  # asked to pretrain
        ("pretrained:codebook: EmbCLIP-Codebook, 2000000 env steps: ok\\n", None),  # only one ships
        ("pretrained:baseline: refused, its model.safetensors does not match\\npretrained:codebook: EmbCLIP-Codebook: ok\\n", None),
    ],
)
def test_the_demo_pretrains_both_models_otherwise(tmp_path: Path, shipped: str, from_scratch: str | None) -> None:
    calls = _demo(tmp_path, shipped, from_scratch)
    assert calls.count("pretrain") == 2
    assert not [c for c in calls if "pretrained:" in c]
