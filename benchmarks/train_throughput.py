"""Training throughput: pretrain steps/s against the env alone and the learner alone, one run.

  env      -- the samplers stepping random actions (same envs, workers, resolution): the ceiling
              set by simulation;
  learner  -- PPO updates (epochs x minibatches) on a rollout of the same (T, N) shapes, frozen
              features cached or frames re-encoded exactly as in training: the ceiling set by
              learning;
  train    -- the real loop (collect + update) for a few updates.
Prints one JSON object with the three rates and the ratios train/env and train/learner.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import time

import numpy as np
import torch

from domains.registry import make_env
from transfer.config import load_config
from transfer.ppo.sampler import Sampler
from transfer.ppo.trainer import Trainer, rollout_length
from transfer.training import MODELS, build_policy


def env_rate(cfg, steps: int) -> float:  # noqa: ANN001
    factory = functools.partial(make_env, cfg.domain.name, cfg.domain.split, resolution=cfg.domain.resolution)
    sampler = Sampler(factory, cfg.ppo.num_envs, cfg.ppo.workers, cfg.run.seed + 1)
    rng = np.random.default_rng(0)
    sampler.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        sampler.step(rng.choice([0, 1, 2, 4, 5], cfg.ppo.num_envs))  # Done excluded, as in env_throughput
    rate = steps * cfg.ppo.num_envs / (time.perf_counter() - t0)
    sampler.close()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--model", default="codebook", choices=list(MODELS))
    ap.add_argument("--updates", type=int, default=3)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    args = ap.parse_args()
    cfg = load_config(args.preset, overrides=[f"model.bottleneck={MODELS[args.model]}", *args.sets])
    steps = rollout_length(cfg.ppo.rollout_stages, 10**12)  # the post-warm-up rollout length
    torch.manual_seed(0)
    env_sps = env_rate(cfg, steps)
    factory = functools.partial(make_env, cfg.domain.name, cfg.domain.split, resolution=cfg.domain.resolution, episodes_per_house=cfg.domain.episodes_per_house)
    sampler = Sampler(factory, cfg.ppo.num_envs, cfg.ppo.workers, cfg.run.seed)
    trainer = Trainer(cfg, build_policy(cfg), sampler)
    trainer.policy.train()
    ro = trainer.collect(steps)  # warms up too
    t0 = time.perf_counter()
    trainer.update(ro)
    learner_sps = steps * cfg.ppo.num_envs / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(args.updates):
        trainer.update(trainer.collect(steps))
    train_sps = args.updates * steps * cfg.ppo.num_envs / (time.perf_counter() - t0)
    sampler.close()
    print(json.dumps({
        "preset": args.preset, "model": args.model, "backbone": cfg.model.backbone, "num_envs": cfg.ppo.num_envs, "workers": cfg.ppo.workers,
        "rollout": steps, "epochs": cfg.ppo.epochs, "resolution": cfg.domain.resolution, "bf16": cfg.ppo.bf16,
        "env_steps_per_s": round(env_sps, 1), "learner_steps_per_s": round(learner_sps, 1), "train_steps_per_s": round(train_sps, 1),
        "train_over_env": round(train_sps / env_sps, 3), "train_over_learner": round(train_sps / learner_sps, 3),
        "jemalloc": "jemalloc" in os.environ.get("LD_PRELOAD", ""), "torch_threads": torch.get_num_threads(), "machine": platform.machine(),
    }))


if __name__ == "__main__":
    main()
