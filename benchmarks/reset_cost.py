"""What a reset costs against a step, and what a gymnasium client gets from the registered envs.

Per domain, in one process and one run (the machine is noisy, so only ratios compare):
- `new_house_reset_ms`: a reset that builds a new house (episodes_per_house=1);
- `same_house_reset_ms`: a reset that stays in the built house;
- `step_ms`: a step with a random non-Done action;
- `client_*_steps_per_s`: a client whose policy calls Done at once (every fresh PPO policy
  soon does), through `gymnasium.make` with the registered house reuse, against
  episodes_per_house=1 (the registration before 2026-12-16).
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

import domains  # registers the envs
from domains.registry import make_env
from domains.task import ACTIONS, EpisodeOptions


def _ms(fn, n: int) -> float:
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t0) / n * 1000


def measure(domain: str, resolution: int, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    moves = [i for i, a in enumerate(ACTIONS) if a != "Done"]
    out: dict = {"domain": domain, "resolution": resolution}
    env = make_env(domain, "train", resolution=resolution, episodes=EpisodeOptions(episodes_per_house=1))
    env.reset(seed=seed)
    out["new_house_reset_ms"] = round(_ms(lambda i: env.reset(), n), 2)
    env.close()
    env = make_env(domain, "train", resolution=resolution, episodes=EpisodeOptions(episodes_per_house=10**6))
    env.reset(seed=seed)
    out["same_house_reset_ms"] = round(_ms(lambda i: env.reset(), n), 2)
    out["step_ms"] = round(_ms(lambda i: env.step(int(rng.choice(moves))), n), 2)
    env.close()
    out["same_house_reset_in_steps"] = round(out["same_house_reset_ms"] / out["step_ms"], 2)
    done = ACTIONS.index("Done")
    for label, kwargs in (
        ("registered", {}),
        ("one_episode_per_house", {"episodes_per_house": 1, "min_steps_per_house": 0}),
    ):
        client = gym.make(f"transfer/{domain}-v0", resolution=resolution, **kwargs)
        client.reset(seed=seed)
        t0 = time.perf_counter()
        for _ in range(n):
            _, _, term, trunc, _ = client.step(done)
            if term or trunc:
                client.reset()
        out[f"client_{label}_steps_per_s"] = round(n / (time.perf_counter() - t0), 1)
        client.close()
    out["client_registered_over_one_episode_per_house"] = round(
        out["client_registered_steps_per_s"] / out["client_one_episode_per_house_steps_per_s"], 2
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--domains", default=",".join(domains.DOMAIN_NAMES))
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--resets", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_benchmarks.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.domains, args.resolution, args.resets = "pybullet-houses", 16, 4
    print(
        json.dumps(
            {"rows": [measure(d, args.resolution, args.resets, args.seed) for d in args.domains.split(",")]}
        )
    )


if __name__ == "__main__":
    main()
