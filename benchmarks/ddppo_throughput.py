"""DD-PPO throughput: pretraining steps/s on 1 and on 2 processes (or any list), in one run.

Each configuration is a real `transfer pretrain` (the same preset and total steps) in a fresh
registry: `--nproc N` starts N ranks with torch's elastic launcher, `ppo.num_envs` and
`ppo.workers` are job-wide, so every configuration steps the same envs with the same number of
sampler processes. Per configuration:

  steps_per_s      -- the median of the per-update `train/fps` rows (the job's env steps per second of
                      collect + update), the first update left out (it pays the first renders);
  end_to_end_s     -- wall time of the whole command: start-up, rendezvous, training, no evaluation.

Prints one JSON object; `speedup` is each configuration's steps_per_s over the first one's.
Configurations are `NPROC:DEVICE[:bf16]`, e.g. `--configs 1:cpu,2:cpu` (default) or, on a GPU
machine, `--configs 1:cpu,1:cuda,1:cuda:bf16` (benchmarks/gpu_check.sh).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(nproc: int, device: str, bf16: bool, args: argparse.Namespace, folder: Path) -> dict:
    db = folder / f"n{nproc}-{device}{'-bf16' if bf16 else ''}.db"
    sets = [
        f"ppo.total_steps={args.total_steps}",
        "run.eval_episodes=0",
        f"run.checkpoint_every={args.total_steps}",
        f"run.device={device}",
        f"ppo.bf16={'true' if bf16 else 'false'}",
        *args.sets,
    ]
    cmd = [
        sys.executable,
        "-m",
        "cli",
        "pretrain",
        "--preset",
        args.preset,
        "--model",
        args.model,
        "--db",
        str(db),
        "--nproc",
        str(nproc),
    ]
    cmd += [a for s in sets for a in ("--set", s)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(
            f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}"
        )
    with sqlite3.connect(db) as c:
        fps = [v for (v,) in c.execute("SELECT value FROM metrics WHERE name = 'train/fps' ORDER BY step")]
        steps = c.execute("SELECT MAX(step) FROM metrics").fetchone()[0]
    steady = fps[1:] or fps
    return {
        "nproc": nproc,
        "device": device,
        "bf16": bf16,
        "steps": steps,
        "updates": len(fps),
        "steps_per_s": round(statistics.median(steady), 1),
        "steps_per_s_range": [round(min(steady), 1), round(max(steady), 1)],
        "end_to_end_s": round(wall, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--model", default="codebook")
    ap.add_argument("--total-steps", type=int, default=8192)
    ap.add_argument("--configs", default="1:cpu,2:cpu", help="Comma list of NPROC:DEVICE[:bf16].")
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        help="Extra config override for every configuration.",
    )
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_benchmarks.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.preset, args.total_steps, args.configs = "smoke", 128, "1:cpu"
    configs = []
    for item in args.configs.split(","):
        parts = item.split(":")
        configs.append(
            (int(parts[0]), parts[1] if len(parts) > 1 else "cpu", len(parts) > 2 and parts[2] == "bf16")
        )
    with tempfile.TemporaryDirectory() as tmp:
        results = [measure(n, d, b, args, Path(tmp)) for n, d, b in configs]
    base = results[0]["steps_per_s"]
    for r in results:
        r["speedup"] = round(r["steps_per_s"] / base, 3)
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    print(
        json.dumps(
            {
                "benchmark": "ddppo_throughput",
                "preset": args.preset,
                "model": args.model,
                "total_steps": args.total_steps,
                "overrides": args.sets,
                "cpu_cores": os.cpu_count(),
                "machine": platform.machine(),
                "torch": torch.__version__,
                "gpu": gpu,
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
