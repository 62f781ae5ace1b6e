"""What a trained agent's evaluation costs in one process against `--workers` processes, on the same episodes.

A shipped agent (or `--agent DB#RUN`) plays `--episodes` manifest episodes of a domain's split
five times: in this process, with the SPL reference cache emptied (the first evaluation a
process makes), again (warm), and again on one torch thread; then split over `--workers` evaluation processes
(`evaluate_policy(workers=...)`), first as they start (their caches cold) and again (warm: a
sweep's next trial, a curve's next checkpoint). Every episode must play the same actions all five
times, since each samples from its own (seed, episode) stream; the script exits 1 if not. Prints
one JSON object; the machine is noisy, so compare the ratios measured in the same run.

    python benchmarks/eval_throughput.py --domain pybullet-houses --episodes 40
    python benchmarks/eval_throughput.py --domain sapien-scenes --episodes 20
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from domains.task import forget_references
from transfer.jobs import evaluation
from transfer.learn.policy import EmbCLIPPolicy
from transfer.runs.shipped import resolve_shipped
from transfer.runs.store import RunStore


def load_agent(ref: str, scratch: Path) -> tuple[EmbCLIPPolicy, int]:
    """A run's latest policy (`DB#RUN`) or a shipped agent's (`pretrained:NAME`, imported into a
    scratch registry as `transfer eval --run` imports it, its hashes checked), and its frame size.
    The same as probes/registry_refs.py's: repeated so that benchmarks/ reads nothing of probes/."""
    db, _, run = ref.rpartition("#") if "#" in ref else (str(scratch / "runs.db"), "", ref)
    store = RunStore.open(Path(db))
    policy, cfg, _ = evaluation.load_run_policy(store, resolve_shipped(store, run))
    return policy, cfg.domain.resolution


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--agent",
        default="pretrained:codebook",
        help="a shipped agent, or DB#RUN for a run's latest checkpoint",
    )
    ap.add_argument("--domain", default="pybullet-houses", choices=["pybullet-houses", "sapien-scenes"])
    ap.add_argument("--split", default="val")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--workers", type=int, default=evaluation.EVAL_WORKERS)
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_benchmarks.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.workers = 2, 2
    with tempfile.TemporaryDirectory() as scratch:
        policy, resolution = load_agent(args.agent, Path(scratch))
    timings: dict[str, float] = {}
    played = {}

    def timed(name: str, workers: int) -> None:
        t0 = time.perf_counter()
        result = evaluation.evaluate_policy(
            policy, args.domain, args.split, args.episodes, resolution, seed=0, workers=workers
        )
        timings[name] = round(time.perf_counter() - t0, 2)
        played[name] = ([r.actions for r in result.records], result.summary["success_rate"])

    forget_references()
    timed("one_process_cold", 1)
    timed("one_process_warm", 1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # what each worker process runs with
    timed("one_process_one_thread_warm", 1)
    torch.set_num_threads(threads)
    timed("workers_cold", args.workers)
    timed("workers_warm", args.workers)
    same = len({json.dumps(p) for p in played.values()}) == 1
    out = {
        "agent": args.agent,
        "domain": args.domain,
        "split": args.split,
        "episodes": args.episodes,
        "workers": args.workers,
        "torch_threads_one_process": threads,
        "seconds": timings,
        "warm_speedup": round(timings["one_process_warm"] / timings["workers_warm"], 2),
        "cold_speedup": round(timings["one_process_cold"] / timings["workers_cold"], 2),
        "success_rate": played["one_process_cold"][1],
        "same_episodes_played": same,
    }
    print(json.dumps(out, indent=1))
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
