"""How much of the observation reaches the GRU at initialisation: the spread of the GRU input
across observations (mean distance to the mean, over the mean's norm), EmbCLIP against
EmbCLIP-Codebook at several code-score temperatures (`model.codebook_temperature`).

Frames are the first observations of seeded training episodes; the backbone is the one asked for
(semantic_oracle reads semantic frames). Prints one JSON object.

    python probes/codebook_signal.py --backbone semantic_oracle --episodes 48
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from domains.registry import make_env
from transfer.codebook_stats import perplexity
from transfer.config import load_config, observation_of
from transfer.learn.policy import build_policy


def spread(e: torch.Tensor) -> float:
    """Mean distance of the rows to their mean, over the mean's norm: 0 when every observation gives the same input."""
    mean = e.mean(0)
    return float((e - mean).norm(dim=1).mean() / mean.norm())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--backbone", default="semantic_oracle")
    ap.add_argument("--episodes", type=int, default=48)
    ap.add_argument("--temperatures", default="1.0,0.1,0.03,0.01")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.episodes, args.temperatures, args.seeds = 4, "1.0,0.03", "0"
    base = load_config("bench", overrides=[f"model.backbone={args.backbone}"])
    env = make_env(
        base.domain.name, "train", resolution=base.domain.resolution, observation=observation_of(base.model)
    )
    frames, goals = [], []
    try:
        for s in range(args.episodes):
            obs, _ = env.reset(seed=s)
            frames.append(obs["rgb"])
            goals.append(int(obs["goal"]))
    finally:
        env.close()
    x, g = torch.from_numpy(np.stack(frames)), torch.tensor(goals)
    start = torch.full((len(goals),), 6)  # the episode-start action index
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        variants = [("none", 1.0)] + [("codebook", float(t)) for t in args.temperatures.split(",")]
        for bottleneck, t in variants:
            cfg = load_config(
                "bench",
                overrides=[
                    f"model.backbone={args.backbone}",
                    f"model.bottleneck={bottleneck}",
                    f"model.codebook_temperature={t}",
                    f"run.seed={seed}",
                ],
            )
            policy = build_policy(cfg).eval()
            with torch.no_grad():
                e, probs = policy.embed(policy.encode(x), g, start)
            row = {
                "bottleneck": bottleneck,
                "temperature": t,
                "seed": seed,
                "gru_input_spread": round(spread(e), 4),
            }
            if probs is not None:
                u = probs.double().mean(0).numpy()
                row.update(
                    max_code_prob=round(float(probs.max(1).values.mean()), 4),
                    perplexity=round(perplexity(u), 1),
                )
            rows.append(row)
    print(json.dumps({"backbone": args.backbone, "episodes": args.episodes, "rows": rows}))


if __name__ == "__main__":
    main()
