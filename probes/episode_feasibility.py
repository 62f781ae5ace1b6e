"""Is every manifest episode feasible? The expert's plan from each of the first N episodes of
every split, in both domains: the episodes no agent could ever succeed on, and what the walk costs.

Episode i of a split is `reset(seed=i)`'s (domains.manifest), so this walks exactly what every
evaluation scores. A plan is searched with the expert's own planner and budget (`expert_plan`,
the "actions" objective the expert acts by); an episode without one is listed with its seed, house,
goal and start. Minutes: outside `make test`; its result is in docs/domains-and-task.md.

    python probes/episode_feasibility.py --episodes 200 [--domains pybullet-houses,sapien-scenes] [--splits train,val,test]
"""

from __future__ import annotations

import argparse
import json
import time

from domains.expert import NoPlan
from domains.registry import make_env


def walk(domain: str, split: str, episodes: int) -> dict:
    env = make_env(domain, split, resolution=16)
    t0, lengths, impossible = time.perf_counter(), [], []
    for seed in range(episodes):
        ep = env.preview(seed)
        # plan on the drawn episode without rendering it
        env._episode, env._scene = (
            ep,
            env._navscene(ep.house_index),
        )
        try:
            lengths.append(env.expert_plan().length)
        except NoPlan as e:
            impossible.append(
                {
                    "seed": seed,
                    "house": env.house_seed(ep.house_index),
                    "goal": ep.goal,
                    "start": [round(ep.start.x, 2), round(ep.start.y, 2)],
                    "why": str(e),
                }
            )
    env.close()
    return {
        "domain": domain,
        "split": split,
        "episodes": episodes,
        "feasible": episodes - len(impossible),
        "impossible": impossible,
        "mean_plan_length": round(sum(lengths) / max(1, len(lengths)), 1),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--domains", default="pybullet-houses,sapien-scenes")
    ap.add_argument("--splits", default="train,val,test")
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.domains, args.splits = 3, "pybullet-houses", "val"
    rows = [walk(d, s, args.episodes) for d in args.domains.split(",") for s in args.splits.split(",")]
    print(json.dumps({"walks": rows, "impossible": sum(len(r["impossible"]) for r in rows)}, indent=1))


if __name__ == "__main__":
    main()
