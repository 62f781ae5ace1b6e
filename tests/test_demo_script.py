"""The experiment scripts with a stand-in `transfer` that logs each command: scripts/demo.sh's
choice of agents (the shipped agents where both ship, else, or with FROM_SCRATCH=1, a pretrain of
each model first), and the commands of scripts/experiment.sh."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# `runs --json` lists a finished pretrain of each model once one was logged, as the registry would.
FAKE = """#!/usr/bin/env bash
echo "$*" >> "$LOG"
case "$1" in
  shipped) printf '%b' "$SHIPPED" ;;
  runs)
    rows=()
    grep -q '^pretrain --model baseline' "$LOG" && rows+=('{"id": "r-base0001", "status": "finished", "config": {"model": {"bottleneck": "none"}}}')
    grep -q '^pretrain --model codebook' "$LOG" && rows+=('{"id": "r-code0001", "status": "finished", "config": {"model": {"bottleneck": "codebook"}}}')
    (IFS=,; echo "[${rows[*]}]") ;;
  sweep) echo "sweep s-0000000$(wc -l < "$LOG"): 2 trials" ;;
esac
"""


def _demo(
    tmp_path: Path, shipped: str, from_scratch: str | None = None, adapt: str | None = None, **names: str
) -> list[str]:
    fake = tmp_path / "transfer"
    fake.write_text(FAKE)
    fake.chmod(0o755)
    log = tmp_path / "log"
    env = {
        **os.environ,
        "TRANSFER": str(fake),
        "LOG": str(log),
        "SHIPPED": shipped,
        "DEMO_OUT": str(tmp_path / "out"),
    }
    env.pop("FROM_SCRATCH", None)  # the caller's shell must not choose for the test
    for key in ("DEMO_ADAPT", "DEMO_BASELINE", "DEMO_CODEBOOK"):
        env.pop(key, None)
    env.update(names)
    if from_scratch is not None:
        env["FROM_SCRATCH"] = from_scratch
    if adapt is not None:
        env["DEMO_ADAPT"] = adapt
    done = subprocess.run(
        ["bash", "scripts/demo.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return [
        line.split()[0] + (" " + line.split()[line.split().index("--from") + 1] if "--from" in line else "")
        for line in log.read_text().splitlines()
    ]


BOTH = "pretrained:baseline: EmbCLIP, 450560 env steps: ok\\npretrained:codebook: EmbCLIP-Codebook, 450560 env steps: ok\\n"
# Other shipped agents, which the demo adapts only when DEMO_BASELINE / DEMO_CODEBOOK name them.
OTHERS = "pretrained:baseline-2m: EmbCLIP, 2000000 env steps: ok\\npretrained:codebook-2m: EmbCLIP-Codebook, 2000000 env steps: ok\\n"


def test_the_demo_adapts_the_shipped_agents_where_both_ship(tmp_path: Path) -> None:
    calls = _demo(tmp_path, OTHERS + BOTH)
    assert "pretrain" not in calls
    assert [c for c in calls if c.startswith("sweep")] == [
        "sweep pretrained:baseline",
        "sweep pretrained:codebook",
    ]
    assert calls.count("export") == 4 and calls[-1] == "plot"
    (tmp_path / "log").unlink()
    named = _demo(tmp_path, OTHERS + BOTH, DEMO_BASELINE="baseline-2m", DEMO_CODEBOOK="codebook-2m")
    assert [c for c in named if c.startswith("sweep")] == [
        "sweep pretrained:baseline-2m",
        "sweep pretrained:codebook-2m",
    ]


def test_the_demo_kickstarts_its_adaptation_unless_asked_for_the_papers_rl_alone(tmp_path: Path) -> None:
    def sweeps(adapt: str | None) -> list[str]:
        _demo(tmp_path, BOTH, adapt=adapt)
        lines = (tmp_path / "log").read_text().splitlines()
        (tmp_path / "log").unlink()
        return [line for line in lines if line.startswith("sweep")]

    kicked = sweeps(None)
    assert len(kicked) == 2 and all(
        "--set ppo.kickstart_coef=1.0 --set ppo.teacher=explorer" in line for line in kicked
    )
    plain = sweeps("rl")
    assert len(plain) == 2 and not any("ppo.kickstart" in line or "ppo.teacher" in line for line in plain)
    assert [
        line.replace(" --set ppo.kickstart_coef=1.0 --set ppo.teacher=explorer", "") for line in kicked
    ] == plain
    env = {**os.environ, "DEMO_ADAPT": "dagger", "DEMO_OUT": str(tmp_path / "out")}
    bad = subprocess.run(
        ["bash", "scripts/demo.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 2 and bad.stderr.strip() == "DEMO_ADAPT=dagger: unknown; allowed: kickstart, rl"


# only one of the pair ships
@pytest.mark.parametrize(
    "shipped, from_scratch",
    [
        (BOTH, "1"),  # asked to pretrain
        (
            OTHERS + "pretrained:codebook: EmbCLIP-Codebook, 450560 env steps: ok\\n",
            None,
        ),
        (
            "pretrained:baseline: refused, its model.safetensors does not match\\npretrained:codebook: EmbCLIP-Codebook: ok\\n",
            None,
        ),
    ],
)
def test_the_demo_pretrains_both_models_otherwise(
    tmp_path: Path, shipped: str, from_scratch: str | None
) -> None:
    calls = _demo(tmp_path, shipped, from_scratch)
    assert calls.count("pretrain") == 2
    # each from its new pretrain
    assert [c for c in calls if c.startswith("sweep")] == [
        "sweep r-base0001",
        "sweep r-code0001",
    ]


FAKE_SWEEP = r"""#!/usr/bin/env bash
echo "$*" >> "$LOG"
[ "$1" = pack ] && mkdir -p "$5" && echo '{}' > "$5/pack.json"
if [ "$1" = sweep ]; then
  n=$(wc -l < "$LOG")
  id=$(printf 's-%08x' "$n")
  echo "sweep $id: 4 trials"
  echo "  lr 0.0001 seed 0: finished, val SR 0.100 SPL 0.050 (run r-aaaaaa0$n)"
  echo "  lr 0.0003 seed 0: finished, val SR 0.300 SPL 0.150 (run r-bbbbbb0$n)"
  echo "  lr 0.0003 seed 1: finished, val SR 0.200 SPL 0.100 (run r-cccccc0$n)"
  echo "sweep $id finished: best lr 0.0003 (on val SR); \`transfer export --sweep $id\` prints the table"
fi
"""


def _experiment_env(tmp_path: Path) -> dict[str, str]:
    """scripts/experiment.sh's environment with stand-ins for `transfer` and python that log each call to $LOG."""
    fake = tmp_path / "transfer"
    fake.write_text(FAKE_SWEEP)
    fake.chmod(0o755)
    python = tmp_path / "python"
    python.write_text('#!/usr/bin/env bash\necho "python $*" >> "$LOG"\n')
    python.chmod(0o755)
    return {
        **os.environ,
        "TRANSFER": str(fake),
        "PYTHON": str(python),
        "LOG": str(tmp_path / "log"),
        "EXP_OUT": str(tmp_path / "out"),
    }


def test_the_experiment_sweeps_both_agents_both_ways_and_curves_the_best_lr(tmp_path: Path) -> None:
    log, out = tmp_path / "log", tmp_path / "out"
    env = {**_experiment_env(tmp_path), "EXP_ADAPT_STEPS": "50000"}
    done = subprocess.run(
        ["bash", "scripts/experiment.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    calls = log.read_text().splitlines()
    sweeps = [c.split() for c in calls if c.startswith("sweep")]
    pairs = [(c[c.index("--from") + 1], c[c.index("--freeze") + 1]) for c in sweeps]
    # The adaptation module's pair first (the paper's claim), then the entire model's.
    assert pairs == [
        (a, f)
        for f in ("policy,codebook", "none")
        for a in ("pretrained:baseline-2m", "pretrained:codebook-2m")
    ]
    for c in sweeps:  # the same budget, grid and scoring for both agents
        assert (
            c[c.index("--lrs") + 1] == "1e-4,2e-4,3e-4,4e-4"
            and c[c.index("--seeds") + 1] == "0,1,2"
            and c[c.index("--lr-seeds") + 1] == "0"
        )
        assert "ppo.kickstart_coef=1.0" not in c  # the paper's RL alone unless EXP_ADAPT=kickstart
        assert (
            "ppo.total_steps=50000" in c
            and "run.checkpoint_every=10000" in c
            and c[c.index("--test-episodes") + 1] == "200"
        )
        # the lr's choice; two trials at once
        assert c[c.index("--val-episodes") + 1] == "100" and c[c.index("--jobs") + 1] == "2"
    exports = [c for c in calls if c.startswith("export")]
    assert len(exports) == 3 and all(c.count("--sweep") == 4 for c in exports)
    *each, curve = [c for c in calls if c.startswith("python")]
    assert all("probes/val_curve.py" in c and "--episodes 50 " in c for c in [*each, curve])
    runs = curve.split("--runs ")[1].split()[0].split(",")
    # the best lr's two seeds, in four sweeps
    assert len(runs) == 8 and all(r.startswith(f"{out}/runs.db#r-") for r in runs)
    assert not [r for r in runs if "#r-aaaaaa" in r]  # not the other lr's trial
    # Each sweep's curve is scored right after it (so that its pack carries it), the same runs in all.
    assert len(each) == 4 and sorted(
        r for c in each for r in c.split("--runs ")[1].split()[0].split(",")
    ) == sorted(runs)
    assert not [c for c in calls if c.startswith(("pack", "unpack"))]  # only with EXP_PACKS
    bad = subprocess.run(
        ["bash", "scripts/experiment.sh"],
        cwd=ROOT,
        env={**env, "EXP_ADAPT": "dagger"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and bad.stderr.strip() == "EXP_ADAPT=dagger: unknown; allowed: kickstart, rl"


def test_the_experiment_carries_its_sweeps_as_packs_with_exp_packs(tmp_path: Path) -> None:
    """EXP_PACKS=DIR: packs already in DIR are unpacked first; each sweep is packed once, after its curve."""
    log, out, packs = tmp_path / "log", tmp_path / "out", tmp_path / "packs"
    (packs / "s-old00001").mkdir(parents=True)
    (packs / "s-old00001" / "pack.json").write_text("{}")
    (packs / "not-a-pack").mkdir()
    env = {**_experiment_env(tmp_path), "EXP_PACKS": str(packs)}
    done = subprocess.run(
        ["bash", "scripts/experiment.sh"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    calls = [c.split() for c in log.read_text().splitlines()]
    assert (
        calls[0] == ["unpack", f"{packs}/s-old00001/", "--db", f"{out}/runs.db"]
        and sum(c[0] == "unpack" for c in calls) == 1
    )
    names = [c[0] for c in calls]
    packed = [c[c.index("--sweep") + 1] for c in calls if c[0] == "pack"]
    assert len(packed) == 4 and len(set(packed)) == 4
    for sweep in packed:  # after its sweep and its curve, before the next sweep, written aside and moved in
        i = next(i for i, c in enumerate(calls) if c[0] == "pack" and sweep in c)
        assert names[i - 1] == "python" and calls[i][calls[i].index("--out") + 1] == f"{packs}/.new-{sweep}"
    assert sorted(p.name for p in packs.iterdir()) == sorted(["not-a-pack", "s-old00001", *packed])
