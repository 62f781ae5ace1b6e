"""Can the policy imitate the expert at all, given data and gradient steps? Offline behaviour cloning.

The DAgger warm-up (`ppo.imitation_steps`) plateaued at a loss of ~1.0 nats and 0.6 agreement
with the teacher. This separates the two possible reasons: too few gradient steps in the RL
loop, or features and architecture that cannot express the teacher. It records the expert
driving 16 training-house envs (frames, goals, previous actions, episode masks, the expert's
actions) and the same on val houses, then trains each policy variant by behaviour cloning for
`--epochs` passes over the recorded sequences (whole 128-step windows, GRU from zeros at each
window, episode masks inside) and prints, per epoch, the agreement with the expert on the
training data and on val houses, next to the majority-action rate. One JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from domains.task import ACTIONS
from transfer.config import load_config
from transfer.jobs.training import env_factory
from transfer.learn.policy import build_policy
from transfer.learn.ppo.sampler import Sampler

PRESET = "demo"  # the envs recorded and the models fitted; --smoke: "smoke"
WINDOW = 128


def record(split: str, steps: int, envs: int, workers: int, seed: int) -> dict[str, np.ndarray]:
    """(T, N) sequences of the expert driving (the demo preset's envs): frames, goals, previous actions, masks, expert actions."""
    sampler = Sampler(env_factory(load_config(PRESET), split), envs, workers, seed)
    rgb, goal = sampler.reset()
    prev, mask = np.full(envs, len(ACTIONS)), np.zeros(envs, np.float32)
    out: dict[str, list] = {k: [] for k in ("rgb", "goal", "prev", "mask", "expert")}
    for _ in range(steps):
        action = sampler.expert_actions()
        for k, v in (("rgb", rgb), ("goal", goal), ("prev", prev), ("mask", mask), ("expert", action)):
            out[k].append(v)
        batch = sampler.step(action)
        prev = np.where(batch.done, len(ACTIONS), action)
        mask = 1.0 - batch.done.astype(np.float32)
        rgb, goal = batch.rgb, batch.goal
    sampler.close()
    return {k: np.stack(v) for k, v in out.items()}


def encode(policy, frames: np.ndarray) -> torch.Tensor:
    t, n = frames.shape[:2]
    flat = torch.from_numpy(frames.reshape(t * n, *frames.shape[2:]))
    with torch.no_grad():
        feats = torch.cat([policy.encode(flat[i : i + 512]) for i in range(0, len(flat), 512)])
    return feats.view(t, n, *feats.shape[1:])


def agreement(policy, feats: torch.Tensor, data: dict[str, torch.Tensor]) -> float:
    policy.eval()
    hits = total = 0
    with torch.no_grad():
        for s in range(0, feats.shape[0], WINDOW):
            w = slice(s, s + WINDOW)
            out = policy(
                feats[w],
                data["goal"][w],
                data["prev"][w],
                torch.zeros(feats.shape[1], policy.cfg.hidden),
                data["mask"][w],
            )
            hits += int((out.logits.argmax(-1) == data["expert"][w]).sum())
            total += data["expert"][w].numel()
    policy.train()
    return hits / total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--variants",
        default="seg_cnn:codebook,seg_cnn:none,random_cnn:codebook",
        help="backbone:bottleneck, comma-separated",
    )
    ap.add_argument(
        "--train-steps", type=int, default=2048, help="recorded steps per env on training houses (16 envs)"
    )
    ap.add_argument("--val-steps", type=int, default=512)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument(
        "--max-grad-norm", type=float, default=0.5, help="gradient clipping (the PPO default is 0.5)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--cache", type=Path, help="an .npz to keep the recorded sequences in and reuse (same sizes and seed)"
    )
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        global PRESET
        PRESET = "smoke"
        args.train_steps, args.val_steps, args.epochs, args.variants = 16, 8, 1, "random_cnn:codebook"
    t0 = time.perf_counter()
    if args.cache is not None and args.cache.exists():
        with np.load(args.cache) as z:
            raw = {
                split: {k: z[f"{split}/{k}"] for k in ("rgb", "goal", "prev", "mask", "expert")}
                for split in ("train", "val")
            }
    else:
        envs, workers = (4, 1) if args.smoke else (16, 2)
        raw = {
            "train": record("train", args.train_steps, envs, workers, args.seed),
            "val": record("val", args.val_steps, envs, workers, args.seed + 1),
        }
        if args.cache is not None:
            np.savez(args.cache, **{f"{split}/{k}": v for split, d in raw.items() for k, v in d.items()})
    record_s = time.perf_counter() - t0
    tensors = {
        split: {
            k: torch.from_numpy(v).long() if k != "mask" else torch.from_numpy(v)
            for k, v in d.items()
            if k != "rgb"
        }
        for split, d in raw.items()
    }
    counts = np.bincount(raw["train"]["expert"].ravel(), minlength=len(ACTIONS))
    majority = int(counts.argmax())
    result: dict = {
        "train_frames": int(raw["train"]["expert"].size),
        "val_frames": int(raw["val"]["expert"].size),
        "record_s": round(record_s, 1),
        "expert_action_share": {a: round(float(c / counts.sum()), 3) for a, c in zip(ACTIONS, counts)},
        "majority_agreement_val": round(float((raw["val"]["expert"] == majority).mean()), 3),
        "epochs": args.epochs,
        "lr": args.lr,
        "max_grad_norm": args.max_grad_norm,
        "variants": {},
    }
    for variant in args.variants.split(","):
        backbone, bottleneck = variant.split(":")
        torch.manual_seed(args.seed)
        cfg = load_config(PRESET, overrides=[f"model.backbone={backbone}", f"model.bottleneck={bottleneck}"])
        policy = build_policy(cfg)
        feats = {split: encode(policy, d["rgb"]) for split, d in raw.items()}
        params = [p for p in policy.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=args.lr, eps=1e-5)
        train, n_envs = tensors["train"], feats["train"].shape[1]
        curve = []
        t1 = time.perf_counter()
        for epoch in range(args.epochs):
            losses = []
            order = [
                (s, e)
                for s in range(0, feats["train"].shape[0], WINDOW)
                for e in torch.randperm(n_envs).view(4, -1)
            ]
            for k in torch.randperm(len(order)).tolist():
                s, envs = order[k]
                w = slice(s, s + WINDOW)
                out = policy(
                    feats["train"][w][:, envs],
                    train["goal"][w][:, envs],
                    train["prev"][w][:, envs],
                    torch.zeros(len(envs), cfg.model.hidden),
                    train["mask"][w][:, envs],
                )
                loss = F.cross_entropy(
                    out.logits.reshape(-1, out.logits.shape[-1]), train["expert"][w][:, envs].reshape(-1)
                )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, args.max_grad_norm)
                opt.step()
                losses.append(float(loss.detach()))
            # progress
            print(json.dumps({"variant": variant, "epoch": epoch + 1}), file=sys.stderr, flush=True)
            curve.append(
                {
                    "epoch": epoch + 1,
                    "loss": round(float(np.mean(losses)), 3),
                    "train_agreement": round(agreement(policy, feats["train"], train), 3),
                    "val_agreement": round(agreement(policy, feats["val"], tensors["val"]), 3),
                }
            )
        result["variants"][variant] = {"curve": curve, "train_s": round(time.perf_counter() - t1, 1)}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
