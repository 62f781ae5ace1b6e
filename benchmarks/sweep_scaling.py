"""What `transfer sweep --backend ray` costs and buys: one sweep spec run on the local backend with
`--jobs 1`, with `--jobs 2` (what two workers on these two cores can reach at best), and on a Ray
cluster of two one-CPU worker nodes, in one run.

The cluster is started here on loopback (ray.cluster_utils.Cluster, as tests/test_cluster.py
does): a head with no CPUs and two worker nodes of one CPU each, so Ray places one trial on each.
Each mode gets a fresh registry and the same shipped agent, lrs and seeds; what is timed is the
trials phase (the finalisation's test scoring runs on the head either way). The Ray backend's
overhead per trial is what the trial itself does not need: unpacking the source into a scratch
registry, packing the trial, moving the bytes and the head's merge, as the task and the head
measure them. Prints one JSON object; the machine is noisy, so compare ratios of the same run,
and run it alone.

    python benchmarks/sweep_scaling.py --steps 8192 --val-episodes 10
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from sweep_jobs import SMOKE_HELP, add_arguments, sweep_spec

from transfer.jobs import cluster as ray_backend
from transfer.jobs import sweep as sweep_mod
from transfer.requests import Backend
from transfer.runs import sweeps
from transfer.runs.shipped import resolve_shipped
from transfer.runs.store import RunStore

LOOPBACK_ONLY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


def timed(
    db: Path, spec: sweep_mod.SweepSpec, run: Callable[[RunStore, sweep_mod.SweepSpec, str], None]
) -> float:
    """Wall seconds of the trials phase of a fresh sweep of `spec` in `db`, run by `run`."""
    store = RunStore.open(db)
    spec = replace(spec, source=resolve_shipped(store, spec.source))
    sweep = sweep_mod.open_sweep(store, spec)
    t0 = time.perf_counter()
    run(store, spec, sweep)
    wall = time.perf_counter() - t0
    rows = sweeps.trials(store, sweep)
    if any(r["status"] != "finished" for r in rows):
        raise SystemExit(
            f"a trial did not finish: {[(r['lr'], r['seed'], r['status'], r.get('error')) for r in rows]}"
        )
    return round(wall, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap)
    ap.add_argument("--smoke", action="store_true", help=SMOKE_HELP)
    ap.add_argument("--seeds", default="0", help="comma list; trials are 2 lrs x these seeds")
    args = ap.parse_args()
    seeds = tuple(int(s) for s in args.seeds.split(","))
    spec = sweep_spec(args, seeds)
    out: dict[str, object] = {
        "agent": args.agent,
        "domain": args.domain,
        "steps": args.steps,
        "val_episodes": args.val_episodes,
        "trials": 2 * len(seeds),
        "cpus": os.cpu_count(),
    }
    walls: dict[str, float] = {}
    for jobs in (1, 2):
        with tempfile.TemporaryDirectory() as scratch:
            walls[f"local_jobs_{jobs}"] = timed(
                Path(scratch) / "runs.db",
                spec,
                lambda st, sp, sw, j=jobs: sweep_mod.run_trials(st, sp, sw, j),
            )

    os.environ.update(LOOPBACK_ONLY)
    from ray.cluster_utils import Cluster

    loop = {"node_ip_address": "127.0.0.1", "object_store_memory": 200 * 1024 * 1024}
    t0 = time.perf_counter()
    ray_cluster = Cluster(
        initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False, **loop}
    )
    timings: list[dict[str, float]] = []
    try:
        for _ in range(2):
            ray_cluster.add_node(num_cpus=1, **loop)
        ray_cluster.wait_for_nodes()
        backend = Backend("ray", ray_cluster.address)
        with ray_backend.session(backend) as ray:
            out["ray_start_s"] = round(time.perf_counter() - t0, 1)
            with tempfile.TemporaryDirectory() as scratch:
                walls["ray_2_workers"] = timed(
                    Path(scratch) / "runs.db",
                    spec,
                    lambda st, sp, sw: ray_backend.run_trials(
                        ray,
                        st,
                        sp,
                        sw,
                        backend,
                        on_trial=lambda lr, seed, t: timings.append({**t, "lr": lr, "seed": seed}),
                    ),
                )
    finally:
        ray_cluster.shutdown()

    per_trial = []
    for t in timings:
        # Ray's start of the task: scheduling, a worker process started and its imports (torch, the
        # simulators), the source's bytes fetched; paid once per worker process, not per trial. A task
        # queued behind another counts from when a worker freed up (the last end before it began).
        freed = [o["ended_at"] for o in timings if o["ended_at"] <= t["began_at"]]
        start = t["began_at"] - max([t["submitted_at"], *freed])
        # the rest of what the trial itself does not need: the worker's unpack and pack, the bytes
        # back to the head, the head's merge (its import in one transaction)
        back = t["received_at"] - t["ended_at"]
        overhead = t["unpack_s"] + t["pack_s"] + back + t["merge_s"]
        per_trial.append(
            {
                "lr": t["lr"],
                "seed": t["seed"],
                **{k: round(t[k], 2) for k in ("trial_s", "unpack_s", "pack_s", "merge_s", "wait_s")},
                "start_s": round(start, 2),
                "back_s": round(back, 2),
                "mb": round(t["bytes"] / 1e6, 2),
                "overhead_s": round(overhead, 2),
                "overhead_share": round(overhead / t["trial_s"], 4),
                "with_start_share": round((overhead + start) / t["trial_s"], 4),
            }
        )
    out["wall_s"] = walls
    out["ray_trials"] = per_trial
    out["ray_overhead_share_median"] = statistics.median(p["overhead_share"] for p in per_trial)
    out["speedup_ray_over_jobs_1"] = round(walls["local_jobs_1"] / walls["ray_2_workers"], 2)
    # two processes on the same two cores, without Ray: the most two workers could give here
    out["speedup_jobs_2_over_jobs_1"] = round(walls["local_jobs_1"] / walls["local_jobs_2"], 2)
    out["goals"] = {
        "overhead_share_at_most_0.05": out["ray_overhead_share_median"] <= 0.05,
        "speedup_at_least_1.7": out["speedup_ray_over_jobs_1"] >= 1.7,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
