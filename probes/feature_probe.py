"""Can the policy's encoder path tell, from one frame, that Done would succeed? A supervised probe per backbone.

Frames are drawn at starts within 1 m of the goal's reach region (train houses to fit, val houses
to score), each labelled with the task's own success test (goal seen and within 1 m). For each
backbone the policy's trainable encoder path (compressor, goal embedding, combiner) plus one
linear unit is fitted with class-balanced BCE; the score is val balanced accuracy (0.5 = chance),
overall and per goal category. It isolates the features from RL: a backbone that scores near
chance here cannot teach PPO when to call Done. `--settings FIT:SCORE` fits in one domain's train
houses and scores in another's val houses (pybullet-houses:sapien-scenes: does what an encoder
learned to read at home carry over to SAPIEN's look?). semantic_oracle reads the semantic frames
of the same poses (both domains render them): its score is the ceiling of perfect perception. Prints JSON.

    python probes/feature_probe.py --backbones random_cnn,seg_cnn,sem_cnn,semantic_oracle --frames 6000 --epochs 9
    python probes/feature_probe.py --backbones sem_cnn,sem_cnn=other.safetensors   # a second weights file of one kind
    python probes/feature_probe.py --backbones sem_cnn=transfer/weights/sem_cnn_60k.safetensors,efficientnet_lite0 \
        --settings pybullet-houses:pybullet-houses,sapien-scenes:sapien-scenes,pybullet-houses:sapien-scenes
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from domains.registry import make_env
from domains.reward import SEMANTIC_DOMAINS
from domains.spec import GOAL_CATEGORIES
from domains.task import EpisodeOptions
from transfer.config import ModelConfig, observation_of
from transfer.learn.policy import EmbCLIPPolicy


def collect(
    split: str, n: int, resolution: int, seed: int, domain: str = "pybullet-houses"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """n frames (4 headings at each of n/4 starts near a goal), goal indices into the 16 pretraining
    categories (GOAL_CATEGORIES, whatever the domain's own order), success labels, and the semantic
    frames of the same poses (what the semantic_oracle backbone reads; None where the domain renders none)."""
    semantic_ok = domain in SEMANTIC_DOMAINS
    env = make_env(
        domain,
        split,
        resolution=resolution,
        observation="semantic" if semantic_ok else "rgb",
        episodes=EpisodeOptions(episodes_per_house=40, max_start_distance=1.0, min_start_distance=-1),
    )
    frames, semantic, goals, labels = [], [], [], []
    env.reset(seed=seed)
    while len(labels) < n:
        obs, _ = env.reset()
        for _ in range(4):
            ep = env.episode
            frames.append(env.sim.render(ep.pose, env.domain.motion.turn_deg).rgb)
            # with observation semantic, this env's frame slot carries the semantic frame
            semantic.append(obs["rgb"])
            goals.append(GOAL_CATEGORIES.index(ep.goal))
            labels.append(env.would_succeed())
            obs = env.step(env.actions.index("RotateLeft"))[0]
    env.close()
    return (
        torch.from_numpy(np.stack(frames[:n])),
        torch.tensor(goals[:n]),
        torch.tensor(labels[:n], dtype=torch.float32),
        torch.from_numpy(np.stack(semantic[:n])) if semantic_ok else None,
    )


def balanced_accuracy(pred: torch.Tensor, y: torch.Tensor) -> float:
    y = y > 0.5
    return float(((pred & y).sum() / y.sum().clamp(min=1) + (~pred & ~y).sum() / (~y).sum().clamp(min=1)) / 2)


def backbone_config(spec: str) -> ModelConfig:
    """`NAME`, `NAME=WEIGHTS` (a weights file other than the shipped one, e.g. a new distillation), each optionally
    followed by `+FIELD=VALUE` model settings (`efficientnet_lite0+backbone_input=64+backbone_stage=3`) -> the probe's model config."""
    head, *settings = spec.split("+")
    name, _, weights = head.partition("=")
    extra = dict(s.split("=", 1) for s in settings)
    return ModelConfig(
        bottleneck="none", backbone=name, backbone_weights=Path(weights) if weights else None, **extra
    )  # type: ignore[arg-type]


def probe(
    backbone: str, train: tuple, val: tuple, resolution: int, epochs: int, lr: float, seed: int
) -> dict:
    torch.manual_seed(seed)
    policy = EmbCLIPPolicy(backbone_config(backbone), GOAL_CATEGORIES, image_size=resolution)
    # which frames of the set this backbone reads
    frames = 3 if observation_of(policy.cfg) == "semantic" else 0
    head = torch.nn.Linear(policy.embed_dim, 1)
    params = [p for p in [*policy.parameters(), *head.parameters()] if p.requires_grad]
    opt = torch.optim.Adam(params, lr)
    if frames == 3 and (train[3] is None or val[3] is None):
        return {
            "backbone": backbone,
            "val_balanced_accuracy": None,
            "skipped": "semantic frames: pybullet-houses only",
        }
    with torch.no_grad():  # frozen backbones: features once
        feats = [
            torch.cat([policy.encode(d[frames][i : i + 500]) for i in range(0, len(d[frames]), 500)])
            for d in (train, val)
        ]
    no_action = torch.full((1,), policy.n_actions, dtype=torch.long)

    def logits(f: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return head(policy.embed(f, g, no_action.expand(len(g)))[0]).squeeze(-1)

    pos = train[2].mean()
    t0, history = time.perf_counter(), []
    for epoch in range(epochs):
        policy.train()
        for idx in torch.randperm(len(train[2])).split(128):
            loss = F.binary_cross_entropy_with_logits(
                logits(feats[0][idx], train[1][idx]), train[2][idx], pos_weight=(1 - pos) / pos
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
        policy.eval()
        with torch.no_grad():
            history.append(
                {
                    "epoch": epoch + 1,
                    **{
                        name: round(balanced_accuracy(logits(f, d[1]) > 0, d[2]), 4)
                        for name, f, d in (("train", feats[0], train), ("val", feats[1], val))
                    },
                }
            )
    with torch.no_grad():
        pred = logits(feats[1], val[1]) > 0
    per_goal = {
        GOAL_CATEGORIES[g]: {
            "balanced_accuracy": round(balanced_accuracy(pred[val[1] == g], val[2][val[1] == g]), 4),
            "frames": int((val[1] == g).sum()),
        }
        for g in sorted(set(val[1].tolist()))
    }
    return {
        "backbone": backbone,
        "val_balanced_accuracy": history[-1]["val"],
        "per_goal": per_goal,
        "history": history,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def frames_of(domain: str, split: str, n: int, resolution: int, seed: int, cache: str | None) -> tuple:
    """`collect`, read from `CACHE-DOMAIN-SPLIT-N.pt` when that file exists, else written to it."""
    path = Path(f"{cache}-{domain}-{split}-{n}.pt") if cache else None
    if path is not None and path.exists():
        return tuple(torch.load(path, weights_only=True))
    found = collect(split, n, resolution, seed, domain)
    if path is not None:
        torch.save(found, path)
    return found


def markdown(result: dict) -> str:
    """The probe's JSON as two markdown tables: val balanced accuracy by setting and encoder, then by goal."""
    settings = [f"{r['fit']} -> {r['score']}" for r in result["settings"]]
    encoders = list(dict.fromkeys(p["backbone"] for r in result["settings"] for p in r["probes"]))
    short = lambda b: b.split("=")[0] + (" (" + Path(b.split("=")[1]).stem + ")" if "=" in b else "")
    cell = lambda p: (
        "n/a" if p is None or p["val_balanced_accuracy"] is None else f"{p['val_balanced_accuracy']:.3f}"
    )
    find = lambda r, b: next((p for p in r["probes"] if p["backbone"] == b), None)
    lines = ["| encoder | " + " | ".join(settings) + " |", "|---|" + "---:|" * len(settings)]
    lines += [
        f"| {short(b)} | " + " | ".join(cell(find(r, b)) for r in result["settings"]) + " |" for b in encoders
    ]
    for r, name in zip(result["settings"], settings):
        goals = sorted({g for p in r["probes"] for g in p.get("per_goal", {})})
        lines += ["", f"Per goal, {name} (val balanced accuracy; frames scored):", ""]
        lines += [
            "| goal | frames | " + " | ".join(short(b) for b in encoders) + " |",
            "|---|---:|" + "---:|" * len(encoders),
        ]
        for g in goals:
            frames = next(p["per_goal"][g]["frames"] for p in r["probes"] if g in p.get("per_goal", {}))
            vals = [find(r, b) for b in encoders]
            lines.append(
                f"| {g} | {frames} | "
                + " | ".join(
                    f"{v['per_goal'][g]['balanced_accuracy']:.3f}"
                    if v and g in v.get("per_goal", {})
                    else "n/a"
                    for v in vals
                )
                + " |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--backbones",
        default="random_cnn,seg_cnn",
        help="comma-separated NAME or NAME=WEIGHTS_FILE, each with optional +FIELD=VALUE",
    )
    ap.add_argument(
        "--settings",
        default="pybullet-houses:pybullet-houses",
        help="comma-separated FIT_DOMAIN:SCORE_DOMAIN",
    )
    ap.add_argument("--frames", type=int, default=6000)
    ap.add_argument("--val-frames", type=int, default=1500)
    ap.add_argument("--epochs", type=int, default=9)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--cache",
        default=None,
        help="a file prefix: collected frames are read from PREFIX-DOMAIN-SPLIT-N.pt if it exists, else written to it",
    )
    ap.add_argument(
        "--table",
        default=None,
        help="a JSON this script printed: print it as markdown tables instead of probing",
    )
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.table is not None:
        print(markdown(json.loads(Path(args.table).read_text())), end="")
        return
    if args.smoke:
        args.frames, args.val_frames, args.epochs, args.backbones = 64, 32, 1, "random_cnn,semantic_oracle"
    results = []
    for setting in args.settings.split(","):
        fit, _, score = setting.partition(":")
        t0 = time.perf_counter()
        train = frames_of(fit, "train", args.frames, args.resolution, args.seed, args.cache)
        val = frames_of(score or fit, "val", args.val_frames, args.resolution, args.seed + 1, args.cache)
        results.append(
            {
                "fit": fit,
                "score": score or fit,
                "positive_fraction": {
                    "train": round(float(train[2].mean()), 4),
                    "val": round(float(val[2].mean()), 4),
                },
                "collect_seconds": round(time.perf_counter() - t0, 1),
                "probes": [
                    probe(b, train, val, args.resolution, args.epochs, args.lr, args.seed)
                    for b in args.backbones.split(",")
                ],
            }
        )
    print(json.dumps({"frames": args.frames, "val_frames": args.val_frames, "settings": results}, indent=1))


if __name__ == "__main__":
    main()
