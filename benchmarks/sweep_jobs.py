"""What `transfer sweep --jobs 2` buys over `--jobs 1` on this machine: the same sweep run both ways.

A shipped agent is adapted to a domain over two learning rates at one seed (two trials), each
trial `--steps` PPO steps and scored on `--val-episodes` val episodes, first with one trial
process at a time (all the cores), then with two at once (a share of the cores each,
`sweep.trial_threads`). Each run gets its own fresh registry, and the test scoring that ends a
sweep is left out of the timing (it plays in one process either way), so what is timed is the
trials: adaptation plus their val scores. Prints one JSON object; the machine is noisy, so
compare the ratio measured in the same run, and run it alone.

    python benchmarks/sweep_jobs.py --steps 8192 --val-episodes 10
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from transfer.jobs import sweep as sweep_mod
from transfer.runs import sweeps
from transfer.runs.shipped import resolve_shipped
from transfer.runs.store import RunStore


def timed_trials(db: Path, spec: sweep_mod.SweepSpec, jobs: int) -> tuple[float, list[float]]:
    """Wall seconds of the trials phase of a fresh sweep of `spec` in `db`, `jobs` at a time,
    and each trial's own seconds (from its row's start and end)."""
    store = RunStore.open(db)
    spec = replace(spec, source=resolve_shipped(store, spec.source))
    sweep = sweep_mod.open_sweep(store, spec)
    t0 = time.perf_counter()
    sweep_mod.run_trials(store, spec, sweep, jobs)
    wall = time.perf_counter() - t0
    rows = sweeps.trials(store, sweep)
    if any(r["status"] != "finished" for r in rows):
        raise SystemExit(
            f"jobs {jobs}: a trial did not finish: {[(r['lr'], r['status'], r.get('error')) for r in rows]}"
        )
    return round(wall, 1), [round(r["ended"] - r["started"], 1) for r in rows]


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The sweep a benchmark times: a shipped agent, a domain, a trial's size (sweep_scaling.py shares
    them; each script declares its own --smoke)."""
    ap.add_argument("--agent", default="pretrained:codebook-2m", help="a shipped agent")
    ap.add_argument("--domain", default="sapien-scenes", choices=["pybullet-houses", "sapien-scenes"])
    ap.add_argument("--steps", type=int, default=8192, help="PPO steps a trial")
    ap.add_argument("--val-episodes", type=int, default=10)


SMOKE_HELP = "tiny sizes, seconds: checks that the script still runs (tests/test_benchmarks.py)"


def sweep_spec(args: argparse.Namespace, seeds: tuple[int, ...] = (0,)) -> sweep_mod.SweepSpec:
    """Two lrs (1e-4, 4e-4) at `seeds` of the arguments' agent, domain and size (`--smoke`: tiny ones)."""
    preset = None
    if args.smoke:
        args.agent, args.domain, args.steps, args.val_episodes, preset = (
            "pretrained:codebook",
            "pybullet-houses",
            64,
            2,
            "smoke",
        )
    return sweep_mod.SweepSpec(
        source=args.agent,
        domain=args.domain,
        freeze="policy,codebook",
        lrs=(1e-4, 4e-4),
        seeds=seeds,
        preset=preset,
        # the smoke trains in the trial process itself: a sampler process would cost seconds to start
        overrides=(f"ppo.total_steps={args.steps}", *(("ppo.workers=0",) if args.smoke else ())),
        val_episodes=args.val_episodes,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap)
    ap.add_argument("--smoke", action="store_true", help=SMOKE_HELP)
    args = ap.parse_args()
    spec = sweep_spec(args)
    out: dict[str, object] = {
        "agent": args.agent,
        "domain": args.domain,
        "steps": args.steps,
        "val_episodes": args.val_episodes,
        "trials": 2,
    }
    walls = {}
    for jobs in (1, 2):
        with tempfile.TemporaryDirectory() as scratch:
            walls[jobs], trial_s = timed_trials(Path(scratch) / "runs.db", spec, jobs)
        out[f"jobs_{jobs}"] = {"wall_s": walls[jobs], "trial_s": trial_s}
    out["speedup"] = round(walls[1] / max(walls[2], 1e-9), 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
