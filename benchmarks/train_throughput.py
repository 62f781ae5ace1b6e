"""Training throughput: pretrain steps/s against the env alone and the learner alone, one run.

  env (replay) -- a fresh sampler with the training loop's seeds stepping the very actions the
              loop took (its Dones, resets and house changes included): the env work of the
              measured training, alone. The replay's rewards are checked equal to the loop's.
  env (moves)  -- the samplers stepping random moves, Done excluded (as env_throughput): the
              ceiling of rendering alone, without a single reset;
  learner  -- PPO updates (epochs x minibatches) on a rollout of the same (T, N) shapes, frozen
              features cached or frames re-encoded exactly as in training: the ceiling set by
              learning;
  train    -- the real loop (collect + update) for a few updates.
Prints one JSON object with the rates and the ratios of train to each, and two ceilings on the
train/env ratio: the loop's measured CPU time spread over every core (`..._bound`), and its
arithmetic (acting forward and update, counted by torch's FlopCounterMode) run at this machine's
float32 matmul peak per core on top of the env's CPU time (`..._bound_at_sgemm_peak`; only matmuls
and convolutions are counted, so it is an optimistic ceiling).

Why two env figures: an untrained policy calls Done one step in six, so its episodes are short
and resets and house builds are a large part of its env time; a moves-only figure is a ceiling
the loop can never reach at the start of training, the replay is the same work (less the
teacher's planning, with `ppo.imitation_steps`: the replay asks no expert).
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
from torch.utils.flop_counter import FlopCounterMode

from domains.registry import make_env
from domains.task import ACTIONS
from transfer.config import MODELS, PRETRAIN_RECIPES, bottleneck_of, load_config, rollout_length
from transfer.jobs.training import env_factory, resolve_config
from transfer.learn.policy import build_policy
from transfer.learn.ppo.sampler import Sampler
from transfer.learn.ppo.trainer import Trainer, curriculum_stage


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU time so far of these processes (Linux /proc), for the core-time accounting."""
    ticks = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of stat)
    return total / ticks


def _pids(sampler: Sampler) -> list[int]:
    return [os.getpid(), *sampler.worker_pids]


def replay_rate(cfg, actions: list[np.ndarray], timed_from: int) -> tuple[float, np.ndarray, float]:
    """Steps/s of stepping `actions` (T, N) blocks in a sampler seeded as the trainer's; rewards and CPU seconds of the timed part."""
    sampler = Sampler(env_factory(cfg), cfg.ppo.num_envs, cfg.ppo.workers, cfg.run.seed)
    stage = curriculum_stage(cfg.domain.curriculum, 0)
    if stage is not None:  # as Trainer.__init__ before its first reset (later stage changes are not replayed)
        sampler.configure(min_start_distance=stage[0], max_start_distance=stage[1])
    sampler.reset()
    rewards, steps, t0 = [], 0, 0.0
    for k, block in enumerate(actions):
        if k == timed_from:
            t0, cpu0 = time.perf_counter(), cpu_seconds(_pids(sampler))
        for a in block:
            r = sampler.step(a).reward
            if k >= timed_from:
                rewards.append(r)
                steps += len(a)
    rate = steps / (time.perf_counter() - t0)
    cpu = cpu_seconds(_pids(sampler)) - cpu0
    sampler.close()
    return rate, np.stack(rewards), cpu


def env_rate(cfg, steps: int) -> float:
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


def sgemm_gflops(m: int, k: int, n: int, threads: int, repeats: int = 20) -> float:
    """This machine's float32 matmul rate on `threads` torch threads at one shape: the ceiling for dense math here."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _time_matmul(m, k, n, repeats)
    finally:
        torch.set_num_threads(before)


def _time_matmul(m: int, k: int, n: int, repeats: int) -> float:
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(3):
        a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return repeats * 2 * m * k * n / (time.perf_counter() - t0) / 1e9


def flop_ceiling(
    policy,
    cfg,
    rows: int,
    acting_flops: float,
    update_flops: float,
    env_cpu_s: float,
    non_env_cpu_s: float,
    env_sps: float,
) -> dict:
    """The loop's matmuls and convolutions (what FlopCounterMode counts: elementwise work, Adam and
    Python are left out) done at this machine's matmul peak per core, on top of the env's own CPU
    time (`env_cpu_s` a step), spread over every core: a train/env ceiling no tuning of the rest
    could beat. Figures per env step."""
    threads, cores = torch.get_num_threads(), os.cpu_count() or 1
    # the GRU input projection's over one rollout
    shape = (
        rows,
        cfg.model.action_dim + 32 * 49,
        3 * cfg.model.hidden,
    )
    peak_all, peak_one = sgemm_gflops(*shape, threads=threads), sgemm_gflops(*shape, threads=1)
    per_core = 1e9 * max(peak_one, peak_all / threads)
    math_s = (acting_flops + update_flops) / per_core
    with FlopCounterMode(display=False) as cnn:
        policy.encode(torch.zeros(16, cfg.domain.resolution, cfg.domain.resolution, 3, dtype=torch.uint8))
    return {
        "acting_mflop_per_step": round(acting_flops / 1e6, 1),
        "update_mflop_per_step": round(update_flops / 1e6, 1),
        "backbone_mflop_per_frame": round(cnn.get_total_flops() / 16 / 1e6, 1),
        "sgemm_gflops": round(peak_all, 1),
        "sgemm_gflops_1_thread": round(peak_one, 1),
        "non_env_cpu_over_counted_flops_at_peak": round(non_env_cpu_s / math_s, 2),
        "train_over_env_replay_bound_at_sgemm_peak": round(cores / (env_cpu_s + math_s) / env_sps, 3),
    }


def training_loop(cfg) -> tuple[Trainer, Sampler]:
    """The trainer and sampler of the training loop for `cfg`, as pretraining builds them (its teacher included), in train mode."""
    torch.manual_seed(0)
    sampler = Sampler(
        env_factory(cfg), cfg.ppo.num_envs, cfg.ppo.workers, cfg.run.seed, teacher=cfg.ppo.teacher
    )
    trainer = Trainer(cfg, build_policy(cfg), sampler)
    trainer.policy.train()
    return trainer, sampler


def loop_rate(cfg, updates: int) -> float:
    """Env steps/s of the real loop (collect + update) over `updates` rollouts after one untimed one."""
    steps = rollout_length(cfg.ppo.rollout_stages, 10**12)
    trainer, sampler = training_loop(cfg)
    try:
        trainer.update(trainer.collect(steps))  # warm-up: houses built, caches filled
        t0 = time.perf_counter()
        for _ in range(updates):
            trainer.update(trainer.collect(steps))
        return updates * steps * cfg.ppo.num_envs / (time.perf_counter() - t0)
    finally:
        sampler.close()


def side_by_side(base, recipe, updates: int, rounds: int) -> dict:
    """The loop's rate for two configs, alternated round by round so that the machine's drift
    falls on both alike; the cost ratio is recipe seconds per step over base seconds per step."""
    rates: dict[str, list[float]] = {"base": [], "recipe": []}
    for _ in range(rounds):
        rates["base"].append(loop_rate(base, updates))
        rates["recipe"].append(loop_rate(recipe, updates))
    ratios = [b / r for b, r in zip(rates["base"], rates["recipe"])]
    return {
        "base_train_steps_per_s": [round(x, 1) for x in rates["base"]],
        "recipe_train_steps_per_s": [round(x, 1) for x in rates["recipe"]],
        "recipe_cost_per_step_over_base": [round(x, 3) for x in ratios],
        "recipe_cost_per_step_over_base_median": round(float(np.median(ratios)), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--model", default="codebook", choices=list(MODELS))
    ap.add_argument("--updates", type=int, default=3)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument(
        "--recipe",
        action="append",
        default=None,
        help="KEY=VALUE on top of the config (repeatable): instead of the breakdown, time the loop with and without them, alternated, and print the cost ratio",
    )
    ap.add_argument(
        "--learned",
        action="store_true",
        help="time the preset's learned recipe (transfer/recipes/, what `transfer pretrain --preset P` trains with) against the "
        "paper's (--paper), alternated; --recipe KEY=VALUE then adds to the learned side (e.g. ppo.imitation_steps=1 for its PPO phase)",
    )
    ap.add_argument(
        "--base",
        choices=["paper", "learned"],
        default="paper",
        help="with --learned: what the learned side is timed against; learned: the learned recipe without the --recipe extras "
        "(e.g. the general encoder against the sem_cnn recipe: --learned --base learned --recipe model.backbone=efficientnet_lite0 "
        "--recipe model.backbone_weights=null)",
    )
    ap.add_argument(
        "--rounds", type=int, default=2, help="with --recipe or --learned: alternations of base and recipe"
    )
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_benchmarks.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.preset, args.updates = "smoke", 1
    cfg = load_config(args.preset, overrides=[f"model.bottleneck={bottleneck_of(args.model)}", *args.sets])
    if args.recipe is not None or args.learned:
        extra = args.recipe or []
        if args.learned and args.preset not in PRETRAIN_RECIPES:
            raise SystemExit(
                f"preset {args.preset!r} has no learned recipe; allowed: {', '.join(PRETRAIN_RECIPES)}"
            )
        # The config `transfer pretrain` would train: the recipe laid under the preset as it does.
        recipe = resolve_config(
            "pybullet-houses", args.model, args.preset, None, [*args.sets, *extra], paper=not args.learned
        )
        if args.learned and args.base == "learned":
            cfg = resolve_config(
                "pybullet-houses", args.model, args.preset, None, list(args.sets), paper=False
            )
        rounds = 1 if args.smoke else args.rounds
        out = {
            "preset": args.preset,
            "model": args.model,
            "learned": args.learned,
            "base": args.base if args.learned else "paper",
            "recipe": extra,
            "updates": args.updates,
            **side_by_side(cfg, recipe, args.updates, rounds),
        }
        print(
            json.dumps(
                {**out, "cores": os.cpu_count(), "jemalloc": "jemalloc" in os.environ.get("LD_PRELOAD", "")}
            )
        )
        return
    steps = rollout_length(cfg.ppo.rollout_stages, 10**12)  # the post-warm-up rollout length
    env_sps = env_rate(cfg, steps)
    trainer, sampler = training_loop(cfg)
    with FlopCounterMode(display=False) as acting:
        ro = trainer.collect(steps)  # warms up too
    actions = [ro.actions.cpu().numpy()]
    t0 = time.perf_counter()
    trainer.update(ro)
    learner_sps = steps * cfg.ppo.num_envs / (time.perf_counter() - t0)
    with FlopCounterMode(display=False) as learning:  # counted apart: the counter slows an update by ~1.7x
        trainer.update(ro)
    rewards = []
    t0, cpu0 = time.perf_counter(), cpu_seconds(_pids(sampler))
    for _ in range(args.updates):
        ro = trainer.collect(steps)
        trainer.update(ro)
        actions.append(ro.actions.cpu().numpy())
        rewards.append(ro.rewards.cpu().numpy())
    train_wall = time.perf_counter() - t0
    train_cpu = cpu_seconds(_pids(sampler)) - cpu0
    train_sps = args.updates * steps * cfg.ppo.num_envs / train_wall
    sampler.close()
    replay_sps, replay_rewards, replay_cpu = replay_rate(cfg, actions, timed_from=1)
    # the timed steps; one rollout's
    n_steps, n_one = (
        args.updates * steps * cfg.ppo.num_envs,
        steps * cfg.ppo.num_envs,
    )
    cores = os.cpu_count() or 1
    # With every core busy the loop could do no better than its CPU time spread over all cores:
    # the best train/env ratio this work allows here, however it were overlapped.
    bound = (n_steps / (train_cpu / cores)) / replay_sps
    ceiling = flop_ceiling(
        trainer.policy,
        cfg,
        n_one,
        acting.get_total_flops() / n_one,
        learning.get_total_flops() / n_one,
        replay_cpu / n_steps,
        (train_cpu - replay_cpu) / n_steps,
        replay_sps,
    )
    done_fraction = float(np.mean(np.concatenate(actions[1:]) == ACTIONS.index("Done")))
    print(
        json.dumps(
            {
                "preset": args.preset,
                "model": args.model,
                "backbone": cfg.model.backbone,
                "num_envs": cfg.ppo.num_envs,
                "workers": cfg.ppo.workers,
                "rollout": steps,
                "epochs": cfg.ppo.epochs,
                "resolution": cfg.domain.resolution,
                "bf16": cfg.ppo.bf16,
                "env_replay_steps_per_s": round(replay_sps, 1),
                "env_moves_steps_per_s": round(env_sps, 1),
                "learner_steps_per_s": round(learner_sps, 1),
                "train_steps_per_s": round(train_sps, 1),
                "train_over_env_replay": round(train_sps / replay_sps, 3),
                "train_over_env_moves": round(train_sps / env_sps, 3),
                "train_over_learner": round(train_sps / learner_sps, 3),
                "done_fraction": round(done_fraction, 3),
                "replay_matches_training": bool(np.allclose(replay_rewards, np.concatenate(rewards))),
                "cores": cores,
                "train_cores_busy": round(train_cpu / train_wall, 2),
                "replay_cores_busy": round(replay_cpu * replay_sps / n_steps, 2),
                "train_cpu_ms_per_step": round(1e3 * train_cpu / n_steps, 3),
                "replay_cpu_ms_per_step": round(1e3 * replay_cpu / n_steps, 3),
                "train_over_env_replay_bound": round(bound, 3),
                **ceiling,
                "jemalloc": "jemalloc" in os.environ.get("LD_PRELOAD", ""),
                "torch_threads": torch.get_num_threads(),
                "machine": platform.machine(),
            }
        )
    )


if __name__ == "__main__":
    main()
