"""The goal-in-view label from the frame's own segmentation against a 128 px visibility render.

`env.goal_in_view()` reads the object ids PyBullet's frame render fills in the same pass; before
2026-12-18 it rendered a separate `visibility_resolution` (128 px) segmentation. On the states of
seeded random walks (MoveAhead twice as often as each turn), both labels side by side: how often
each says in view, how often they agree, and each one's ms per label. Prints one JSON object.

    python probes/view_label.py --episodes 40 --steps 50
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from domains.registry import make_env


def compare(episodes: int, steps: int, resolution: int) -> dict:
    env = make_env("pybullet-houses", "train", resolution=resolution)
    rng = np.random.default_rng(0)
    frame, finer, t_frame, t_finer = [], [], 0.0, 0.0
    for seed in range(episodes):
        env.reset(seed=seed)
        for _ in range(steps):
            t0 = time.perf_counter()
            frame.append(env.goal_in_view())
            t1 = time.perf_counter()
            env._visible_at = None  # a fresh render every time, as the label cost before
            finer.append(env._any_visible(env.scene.instances[env.episode.goal]))
            t2 = time.perf_counter()
            t_frame, t_finer = t_frame + t1 - t0, t_finer + t2 - t1
            _, _, term, trunc, _ = env.step(int(rng.choice([0, 0, 1, 2])))
            if term or trunc:
                break
    env.close()
    a, b = np.array(frame), np.array(finer)
    return {
        "states": len(a),
        "resolution": resolution,
        "in_view_frame": round(float(a.mean()), 4),
        "in_view_128px": round(float(b.mean()), 4),
        "agreement": round(float((a == b).mean()), 4),
        "only_128px": int((b & ~a).sum()),
        "only_frame": int((a & ~b).sum()),
        "ms_per_label_frame": round(1000 * t_frame / len(a), 4),
        "ms_per_label_128px": round(1000 * t_finer / len(a), 3),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--steps", type=int, default=50, help="random-walk steps per episode at most")
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument(
        "--smoke", action="store_true", help="2 episodes of 5 steps at 32 px: checks the script runs"
    )
    args = p.parse_args()
    if args.smoke:
        args.episodes, args.steps, args.resolution = 2, 5, 32
    print(json.dumps(compare(args.episodes, args.steps, args.resolution)))


if __name__ == "__main__":
    main()
