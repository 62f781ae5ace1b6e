"""Rollout collection: grouped (acting for one sampler group while the others render) vs lockstep.

Three variants collect 128-step rollouts of the demo preset (16 envs, 2 workers, 64 px, an
untrained codebook agent), in turn so that machine noise falls on all:
  lockstep, 2 threads -- the earlier loop: all envs' actions at once, then wait for every worker;
  lockstep, 1 thread  -- the same with one torch thread (what the overlap alone is compared to);
  grouped             -- Trainer.collect as it is: group by group, one torch thread.
Prints the fastest of `--repeats` rollouts per variant as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from transfer.config import load_config
from transfer.jobs.training import env_factory
from transfer.learn.policy import build_policy
from transfer.learn.ppo.sampler import Sampler, StepBatch
from transfer.learn.ppo.trainer import Trainer


class LockstepSampler(Sampler):
    """All envs as one group: step_async sends every worker its share, step_wait waits for all."""

    @property
    def groups(self) -> list[tuple[int, int]]:
        return [(0, self.num_envs)]

    def step_async(self, group: int, actions: np.ndarray) -> None:
        for conn, (lo, hi) in zip(self._conns, self._bounds):
            conn.send(("step", actions[lo:hi]))

    def step_wait(self, group: int) -> StepBatch:
        parts = [self._receive(i) for i in range(len(self._conns))]
        return StepBatch(*(np.concatenate([p[k] for p in parts]) for k in range(7)))


def collect_seconds(
    cls: type[Sampler], cfg, threads: int, repeats: int, steps: int, warmup: int = 32
) -> float:
    sampler = cls(env_factory(cfg), cfg.ppo.num_envs, cfg.ppo.workers, cfg.run.seed)
    trainer = Trainer(cfg, build_policy(cfg), sampler)
    trainer.policy.train()
    trainer.collect(warmup)
    saved = torch.get_num_threads()
    best = float("inf")
    try:
        for _ in range(repeats):
            torch.set_num_threads(threads)  # with several groups Trainer.collect itself drops to 1 thread
            t0 = time.perf_counter()
            trainer.collect(steps)
            best = min(best, time.perf_counter() - t0)
    finally:
        torch.set_num_threads(saved)
        sampler.close()
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    warmup = 32
    if args.smoke:
        args.repeats, args.steps, warmup = 1, 8, 2
    cfg = load_config("smoke" if args.smoke else "demo", overrides=["model.bottleneck=codebook"])
    n = args.steps * cfg.ppo.num_envs
    variants = (
        ("lockstep_2_threads", LockstepSampler, 2),
        ("lockstep_1_thread", LockstepSampler, 1),
        ("grouped", Sampler, 2),
    )
    out = {
        f"{name}_steps_per_s": round(
            n / collect_seconds(cls, cfg, threads, args.repeats, args.steps, warmup), 1
        )
        for name, cls, threads in variants
    }
    out["grouped_over_lockstep_2_threads"] = round(
        out["grouped_steps_per_s"] / out["lockstep_2_threads_steps_per_s"], 3
    )
    out["grouped_over_lockstep_1_thread"] = round(
        out["grouped_steps_per_s"] / out["lockstep_1_thread_steps_per_s"], 3
    )
    print(
        json.dumps({"num_envs": cfg.ppo.num_envs, "workers": cfg.ppo.workers, "rollout": args.steps, **out})
    )


if __name__ == "__main__":
    main()
