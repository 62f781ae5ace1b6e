"""Env steps/s of a policy that calls Done at every step, with and without `domain.min_steps_per_house`.

An agent collapsed onto Done (as every demo agent is within 10k steps) plays one-step episodes.
Counting only episodes (`episodes_per_house` 8), each sampler env then builds a new house every
8 steps (~50 ms each); the minimum keeps a house for at least that many steps. Both variants
run in this process, in turn, with the demo preset's envs and workers; prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from domains.task import ACTIONS
from transfer.config import load_config
from transfer.jobs.training import env_factory
from transfer.learn.ppo.sampler import Sampler


def rate(cfg, steps: int, warmup: int = 16) -> float:
    sampler = Sampler(env_factory(cfg), cfg.ppo.num_envs, cfg.ppo.workers, cfg.run.seed)
    sampler.reset()
    done = np.full(cfg.ppo.num_envs, ACTIONS.index("Done"))
    for _ in range(warmup):
        sampler.step(done)
    t0 = time.perf_counter()
    for _ in range(steps):
        sampler.step(done)
    out = steps * cfg.ppo.num_envs / (time.perf_counter() - t0)
    sampler.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    preset, warmup = "demo", 16
    if args.smoke:
        args.steps, preset, warmup = 8, "smoke", 2
    cfg = load_config(preset)
    by_episodes = rate(load_config(preset, overrides=["domain.min_steps_per_house=0"]), args.steps, warmup)
    with_minimum = rate(cfg, args.steps, warmup)
    print(
        json.dumps(
            {
                "episodes_per_house": cfg.domain.episodes_per_house,
                "min_steps_per_house": cfg.domain.min_steps_per_house,
                "num_envs": cfg.ppo.num_envs,
                "workers": cfg.ppo.workers,
                "steps": args.steps,
                "episodes_only_steps_per_s": round(by_episodes, 1),
                "with_minimum_steps_per_s": round(with_minimum, 1),
                "speedup": round(with_minimum / by_episodes, 2),
            }
        )
    )


if __name__ == "__main__":
    main()
