"""How scored episodes end: a success, a Done that failed (the agent stopped where the goal was
not in reach), or the domain's step limit. Prints JSON, one entry per eval run.

    python probes/episode_endings.py --runs exp/runs.db#r-9255083e,exp/runs.db#r-d6a7a439

An evaluation ends an episode at the first Done (transfer.jobs.episodes plays with failed Dones
ending it), so a failed episode shorter than the step limit is one the agent stopped. The step
penalty pays an agent to stop early where it seldom succeeds, which this tells apart from
wandering until the limit.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from registry_refs import run_refs

from domains.registry import domain_spec
from transfer.runs.store import RunStore


def endings(episodes: list[tuple[bool, int]], max_steps: int) -> dict[str, float | int]:
    """(success, length) pairs -> counts of each ending and the mean length of the failed stops."""
    stops = [n for ok, n in episodes if not ok and n < max_steps]
    return {
        "episodes": len(episodes),
        "success": sum(ok for ok, _ in episodes),
        "failed_done": len(stops),
        "step_limit": sum(not ok and n >= max_steps for ok, n in episodes),
        "failed_done_mean_length": round(sum(stops) / len(stops), 1) if stops else 0.0,
    }


def run_endings(db: Path, run: str) -> dict[str, float | int | str]:
    store = RunStore.open(db)
    row = store.get(run)
    if row["kind"] != "eval" or row["status"] != "finished":
        raise SystemExit(f"{run}: a {row['status']} {row['kind']} run; allowed: a finished eval run")
    max_steps = domain_spec(row["config"]["domain"]).max_steps
    eps = [(bool(e["success"]), int(e["length"])) for e in store.episodes(run)]
    return {
        "run": f"{db}#{run}",
        "domain": row["config"]["domain"],
        "max_steps": max_steps,
        **endings(eps, max_steps),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", help="eval runs, comma-separated: RUN or FILE.db#RUN")
    ap.add_argument("--db", type=Path, default=Path("runs.db"))
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="hand-built episodes, no registry: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        print(json.dumps({"smoke": endings([(True, 40), (False, 12), (False, 500)], 500)}))
        return
    if not args.runs:
        raise SystemExit("give --runs: eval runs (RUN or FILE.db#RUN, comma-separated)")
    print(json.dumps({"runs": [run_endings(db, run) for db, run in run_refs(args.runs, args.db)]}, indent=1))


if __name__ == "__main__":
    main()
