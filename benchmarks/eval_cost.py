"""What an evaluation costs with SPL's references searched afresh, against the same episodes again.

A random agent on `--episodes` seeded val episodes of a domain, scored twice in one process: first
with the reference cache emptied (every episode's two exact A* searches run, as the first
evaluation of a manifest does), then again (a sweep's next trial, a run's next checkpoint, the
next agent: the references come from the cache). The two summaries must agree: the cache changes
cost, never a number. Prints one JSON object; the machine is noisy, so compare the ratio.
"""

from __future__ import annotations

import argparse
import json
import time

from domains.task import forget_references
from transfer.jobs.episodes import evaluate


def timed(domain: str, episodes: int, resolution: int) -> tuple[float, dict]:
    t0 = time.perf_counter()
    summary = evaluate(domain, "random", "val", episodes=episodes, resolution=resolution, seed=0).summary
    return time.perf_counter() - t0, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--domain", default="pybullet-houses", choices=["pybullet-houses", "sapien-scenes"])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_benchmarks.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.resolution = 2, 16
    forget_references()
    cold_s, cold = timed(args.domain, args.episodes, args.resolution)
    warm_s, warm = timed(args.domain, args.episodes, args.resolution)
    if cold != warm:
        raise SystemExit(f"the cached references changed the summary: {cold} != {warm}")
    out = {
        "domain": args.domain,
        "episodes": args.episodes,
        "resolution": args.resolution,
        "cold_s_per_episode": round(cold_s / args.episodes, 3),
        "warm_s_per_episode": round(warm_s / args.episodes, 3),
        "cold_over_warm": round(cold_s / warm_s, 2),
        "spl": cold["spl"],
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
