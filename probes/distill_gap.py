"""Does a distilled backbone generalise to unseen houses? `distill.evaluate` on train-split and val-split frames.

`transfer backbone` scores its student on val-split frames only; an agent trained on the
student can still do better in the training houses than in val ones
(docs/notebook/2026-12-18-17-sem-cnn-60k.md: train SR 0.31 against val SR 0.23 at 1M). This scores each weights file on frames of both
splits, the train ones drawn with the distillation's own seed (so largely frames it was fitted
on), the val ones as `transfer backbone` draws them. Prints JSON.

    python probes/distill_gap.py --weights DEFAULT,transfer/weights/sem_cnn_60k.safetensors --frames 2000
"""

from __future__ import annotations

import argparse
import json
import time

from transfer.config import ModelConfig
from transfer.jobs import distill
from transfer.learn.backbones import make_backbone


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--weights",
        default="DEFAULT",
        help="comma-separated sem_cnn weights files; DEFAULT is the shipped default file",
    )
    ap.add_argument("--frames", type=int, default=2000, help="frames of each split")
    ap.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the distillation's seed: train frames with it, val frames with seed + 1",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.frames, args.workers = 16, 1
    t0 = time.perf_counter()
    splits = {
        split: distill.collect_parallel(
            "pybullet-houses", split, args.frames, 64, args.seed + k, args.workers
        )
        for k, split in enumerate(("train", "val"))
    }
    scores = {}
    for w in args.weights.split(","):
        net = make_backbone(
            ModelConfig(backbone="sem_cnn", backbone_weights=None if w == "DEFAULT" else w), 64
        )
        scores[w] = {
            split: {k: round(v, 4) for k, v in distill.evaluate(net, data).items()}
            for split, data in splits.items()
        }
    print(
        json.dumps(
            {
                "frames": args.frames,
                "seed": args.seed,
                "seconds": round(time.perf_counter() - t0, 1),
                "scores": scores,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
