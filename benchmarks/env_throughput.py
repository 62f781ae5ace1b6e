"""Env throughput vs. bare rendering: how much does the ObjectNav env add on top of the renderer?

Measured in one run, on the same houses and the same poses:
  env    -- steps/s of `env.step(a)` for uniformly random actions over every action but Done
            (Done would end nearly every episode); only the step calls are timed, not resets.
  render -- frames/s of the raw renderer alone (for PyBullet: `getCameraImage` with the sim's
            exact arguments) replaying the poses the env visited, view matrices precomputed.
Rounds run env/render/env/render and the best round of each counts, to damp noise on small,
shared machines. overhead_ratio = env seconds per step / render seconds per frame: the cost
of the task logic (motion, collisions, reward, observation copy) relative to the pixels.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import json
import os
import platform
import sys
import time
from collections.abc import Iterator

import numpy as np

from domains.geometry import Pose
from domains.registry import make_env
from domains.task import ACTIONS, ObjectNavEnv

ROUNDS = 2
STEP_ACTIONS = [i for i, name in enumerate(ACTIONS) if name != "Done"]


def env_step_time(env: ObjectNavEnv, steps: int, seed: int, poses: list[Pose] | None = None) -> float:
    """Seconds spent inside `env.step` over `steps` random steps; appends visited poses to `poses`.

    Reset and the action stream are seeded, so every round visits the same poses.
    """
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    total = 0.0
    for _ in range(steps):
        action = int(rng.choice(STEP_ACTIONS))
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        total += time.perf_counter() - t0
        if poses is not None:
            poses.append(env.episode.pose)  # type: ignore[union-attr]
        if terminated or truncated:
            env.reset(seed=int(rng.integers(2**31)))
    return total


def bare_render_rate(env: ObjectNavEnv, poses: list[Pose]) -> float:
    """Frames/s of the env's raw renderer (the sim's public `raw_render`) over `poses` in its loaded house (no task logic)."""
    sim, turn = env.sim, env.domain.motion.turn_deg
    total = 0.0
    for pose in poses:
        t0 = time.perf_counter()
        sim.raw_render(pose, turn)  # type: ignore[attr-defined]  # both sims have it; benchmarks are not type-checked
        total += time.perf_counter() - t0
    return len(poses) / total


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Send fd 1 (Python and C prints) to stderr, so --json leaves exactly one object on stdout."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def measure(domain: str, split: str, resolution: int, steps: int, houses: int, seed: int) -> dict:
    envs = [make_env(domain, split, resolution=resolution, house=k) for k in range(houses)]
    per_house = [steps // houses + (k < steps % houses) for k in range(houses)]
    poses: list[list[Pose]] = [[] for _ in envs]
    env_times, render_times = [], []
    try:
        for r in range(ROUNDS):
            env_times.append(
                sum(
                    env_step_time(e, n, seed * 1000 + k, poses[k] if r == 0 else None)
                    for k, (e, n) in enumerate(zip(envs, per_house))
                )
            )
            render_times.append(sum(len(ps) / bare_render_rate(e, ps) for e, ps in zip(envs, poses)))
    finally:
        for e in envs:
            e.close()
    env_per_step, render_per_frame = min(env_times) / steps, min(render_times) / steps
    ratio = env_per_step / render_per_frame
    try:
        pb_version: str | None = importlib.metadata.version("pybullet")
    except importlib.metadata.PackageNotFoundError:
        pb_version = None
    return {
        "domain": domain,
        "split": split,
        "resolution": resolution,
        "steps": steps,
        "houses": houses,
        "seed": seed,
        "actions": "random, Done excluded",
        "rounds": ROUNDS,
        "env_steps_per_s": round(1 / env_per_step, 1),
        "render_frames_per_s": round(1 / render_per_frame, 1),
        "overhead_ratio": round(ratio, 3),
        "overhead_pct": round(100 * (ratio - 1), 1),
        "python": platform.python_version(),
        "pybullet_version": pb_version,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domain", default="pybullet-houses")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--houses", type=int, default=4)
    ap.add_argument("--split", default="val")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_benchmarks.py)",
    )
    a = ap.parse_args(argv)
    if a.smoke:
        a.steps, a.houses, a.resolution = 24, 1, 16
    if a.steps < a.houses or a.houses < 1:
        ap.error("need --houses >= 1 and --steps >= --houses")
    with _stdout_to_stderr() if a.json else contextlib.nullcontext():
        res = measure(a.domain, a.split, a.resolution, a.steps, a.houses, a.seed)
    if a.json:
        print(json.dumps(res))
        return
    print(
        f"{res['domain']} {res['resolution']}px, {res['steps']} steps over {res['houses']} houses ({res['split']}), "
        f"actions {res['actions']}, best of {res['rounds']} rounds"
    )
    print(f"  env.step     {res['env_steps_per_s']:9.1f} steps/s")
    print(f"  bare render  {res['render_frames_per_s']:9.1f} frames/s")
    print(
        f"  overhead     x{res['overhead_ratio']:.3f} ({res['overhead_pct']:+.1f}%)  "
        f"[{res['machine']}, {res['cpu_count']} CPUs, Python {res['python']}, pybullet {res['pybullet_version']}]"
    )


if __name__ == "__main__":
    main()
