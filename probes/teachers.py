"""The DAgger teachers acted on alone: success, episode length and cost per action, on the same
val episodes; and, with --map, what the frontier teacher saw and walked in one episode.

Per teacher (`ppo.teacher`): `success_rate`, `mean_length` (steps, Done included), `ms_per_action`
(the teacher's own time, the env's step excluded), `action_shares`, `lengths`. The expert's length is the
shortest there is; a searching teacher's excess over it is the search. Prints one JSON object.

    python probes/teachers.py --episodes 20 --map docs/frontier-episode.png --map-seed 16
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path

import numpy as np

from domains.frontier import frontiers
from domains.registry import make_env
from transfer.learn.teacher import TEACHERS, FrontierTeacher, make_teacher


def act(name: str, episodes: int, resolution: int) -> dict:
    env = make_env("pybullet-houses", "val", resolution=resolution)
    lengths, successes, spent, actions = [], 0, 0.0, 0
    counts: Counter[str] = Counter()
    for seed in range(episodes):
        env.reset(seed=seed)
        teacher, done = make_teacher(name), False
        while not done:
            t0 = time.perf_counter()
            a = teacher.action(env)
            spent += time.perf_counter() - t0
            actions += 1
            counts[env.actions[a]] += 1
            _, _, term, trunc, _ = env.step(a)
            done = term or trunc
        successes += int(env.episode.success)
        lengths.append(env.episode.steps)
    env.close()
    return {
        "success_rate": successes / episodes,
        "mean_length": float(np.mean(lengths)),
        "ms_per_action": 1000 * spent / actions,
        "action_shares": {k: round(v / actions, 4) for k, v in counts.most_common()},
        "lengths": lengths,
    }


def draw_map(seed: int, out: Path, resolution: int, at: tuple[int, ...] = (12, 40, 80)) -> Path:
    """Snapshots of the frontier teacher's seen map at steps `at` and at the episode's end."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    env = make_env("pybullet-houses", "val", resolution=resolution)
    env.reset(seed=seed)
    teacher = make_teacher("frontier")
    assert isinstance(teacher, FrontierTeacher)
    path: list[tuple[float, float]] = []
    snaps: list[tuple[int, np.ndarray, list[tuple[float, float]]]] = []
    done = False
    while not done:
        a = teacher.action(env)
        path.append((env.episode.pose.x, env.episode.pose.y))
        if env.episode.steps in at:
            snaps.append((env.episode.steps, teacher.seen.copy(), list(path)))
        _, _, term, trunc, _ = env.step(a)
        done = term or trunc
    snaps.append((env.episode.steps, teacher.seen.copy(), list(path)))
    grid, opaque = env.scene.grid, teacher.opaque
    fig = Figure(figsize=(4.2 * len(snaps), 4.4), dpi=90)
    FigureCanvasAgg(fig)
    extent = (
        grid.origin[0],
        grid.origin[0] + grid.shape[1] * grid.cell,
        grid.origin[1],
        grid.origin[1] + grid.shape[0] * grid.cell,
    )
    for i, (step, seen, walked) in enumerate(snaps):
        ax = fig.add_subplot(1, len(snaps), i + 1)
        img = np.zeros((*grid.shape, 3))
        img[grid.free] = (0.35, 0.35, 0.35)  # free, not seen yet
        img[seen & grid.free] = (0.80, 0.90, 0.80)  # free and seen
        img[opaque] = (0.0, 0.0, 0.6)  # stops a ray
        img[frontiers(seen, grid.free & ~teacher.given_up) > 0] = (1.0, 0.5, 0.0)
        ax.imshow(img, origin="lower", extent=extent)
        xs, ys = zip(*walked)
        ax.plot(xs, ys, "r-", lw=1)
        ax.plot(xs[0], ys[0], "go")
        for inst in env.scene.instances.get(env.episode.goal, []):
            ax.add_patch(Rectangle(inst.lo[:2], inst.hi[0] - inst.lo[0], inst.hi[1] - inst.lo[1], color="m"))
        end = f", {'success' if env.episode.success else 'failure'}" if i == len(snaps) - 1 else ""
        ax.set_title(f"step {step}{end}", fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
    fig.suptitle(
        f"frontier teacher, val episode {seed}, goal {env.episode.goal} (magenta): seen free (light), unseen (grey), "
        "opaque (blue), frontiers (orange), path (red)",
        fontsize=9,
    )
    env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--teachers", default=",".join(TEACHERS), help=f"comma list of {', '.join(TEACHERS)}")
    p.add_argument(
        "--episodes", type=int, default=20, help="val episodes (seeds 0..N-1), the same for every teacher"
    )
    p.add_argument(
        "--resolution",
        type=int,
        default=32,
        help="frame size: the teachers do not look at frames, the env still renders",
    )
    p.add_argument(
        "--map",
        type=Path,
        default=None,
        help="also draw the frontier teacher's seen map of one episode to this PNG",
    )
    p.add_argument("--map-seed", type=int, default=16)
    p.add_argument(
        "--smoke",
        action="store_true",
        help="2 episodes and a map of episode 0 (teachers-smoke.png in the working folder): checks the script runs",
    )
    args = p.parse_args()
    if args.smoke:
        args.episodes, args.map, args.map_seed = 2, Path("teachers-smoke.png"), 0
    names = [t for t in args.teachers.split(",") if t]
    unknown = [t for t in names if t not in TEACHERS]
    if unknown:
        raise SystemExit(f"error: unknown teacher {unknown[0]!r}; allowed: {', '.join(TEACHERS)}")
    result: dict = {
        "episodes": args.episodes,
        "teachers": {t: act(t, args.episodes, args.resolution) for t in names},
    }
    if args.map is not None:
        result["map"] = str(draw_map(args.map_seed, args.map, args.resolution))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
