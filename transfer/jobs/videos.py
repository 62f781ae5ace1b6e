"""Episode videos of what was played, by replaying its recorded actions: the simulator is seeded by
the episode, so the same actions from the same reset walk the same path, and a replay that does not
(its positions differ from the record's) is refused rather than shown as the episode."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from domains.navscene import NavScene
from domains.task import ObjectNavEnv
from transfer.errors import UserError
from transfer.jobs.episodes import open_env
from transfer.report.pictures import topdown_canvas
from transfer.report.video import compose, write_video
from transfer.runs.store import RunStore
from transfer.runs.sweeps import sweep_row, trials


@dataclass(frozen=True)
class Played:
    """What a video needs of one episode: the seed its reset took, its actions and positions, goal and outcome."""

    seed: int
    actions: Sequence[int]
    positions: Sequence[Sequence[float]]
    goal: str
    success: bool


def _pose(env: ObjectNavEnv) -> tuple[float, float, float]:
    p = env.episode.pose
    return p.x, p.y, float(p.heading * env.domain.motion.turn_deg)


def episode_video(env: ObjectNavEnv, played: Played, out: Path, title: str) -> list[Path]:
    """`out`.mp4 and `out`.gif of `played`, replayed in `env` (the domain and split it was played in)."""
    obs, _ = env.reset(seed=played.seed)
    frames, poses = [obs["rgb"]], [_pose(env)]
    for action in played.actions:
        obs, *_ = env.step(int(action))
        frames.append(obs["rgb"])
        poses.append(_pose(env))
    walked = [(x, y) for x, y, _ in poses]
    recorded = [(float(p[0]), float(p[1])) for p in played.positions]
    if len(walked) != len(recorded) or any(
        not (math.isclose(a, c, abs_tol=1e-6) and math.isclose(b, d, abs_tol=1e-6))
        for (a, b), (c, d) in zip(walked, recorded)
    ):
        raise UserError(f"{title}: the replayed actions did not walk the recorded path; no video written")
    labels = [env.actions[int(a)] for a in played.actions]
    return draw_episode(env.scene, frames, poses, labels, played.goal, played.success, out, title)


def draw_episode(
    scene: NavScene,
    frames: Sequence[np.ndarray],
    poses: Sequence[tuple[float, float, float]],
    actions: Sequence[str],
    goal: str,
    success: bool,
    out: Path,
    title: str,
) -> list[Path]:
    """`out`.mp4 and `out`.gif: frame t (t = 0 the start) beside the map with poses 0..t, captioned
    with the action that led to it."""
    outcome = "success" if success else "failure"
    canvas, to_pixels = topdown_canvas(
        scene.house,
        goal,
        f"{title}  |  goal: {goal}  |  {outcome}",
        free=scene.grid.free,
        free_origin=scene.grid.origin,
        free_cell=scene.grid.cell,
    )
    last = len(actions)
    video = []
    for t in range(last + 1):
        did = "start" if t == 0 else actions[t - 1]
        end = f"  ->  {outcome}" if t == last else ""
        video.append(compose(frames[t], canvas, to_pixels, poses[: t + 1], f"step {t}/{last}: {did}{end}"))
    return write_video(video, out.with_suffix(".mp4"), out.with_suffix(".gif"))


def check_videos(count: int) -> None:
    if count < 0:
        raise UserError(f"--videos {count}: allowed: 0 (none) or more episodes")


def eval_videos(store: RunStore, eval_run: str, count: int, out_dir: Path, resolution: int) -> list[Path]:
    """Videos of the first `count` episodes of a recorded evaluation, from its registry rows:
    OUT_DIR/episode-NNN.mp4 and .gif. `resolution`: the frames the scored agent saw."""
    check_videos(count)
    if count == 0:
        return []
    config = store.get(eval_run)["config"]
    rows = store.episodes(eval_run)[:count]
    env = open_env(config["domain"], config["split"], resolution)
    written: list[Path] = []
    try:
        for r in rows:
            played = Played(r["seed"], r["actions"], r["positions"], r["goal"], r["success"])
            title = f"{eval_run} episode {r['episode']}"
            written += episode_video(env, played, Path(out_dir) / f"episode-{r['episode']:03d}", title)
    finally:
        env.close()
    return written


def sweep_videos(store: RunStore, sweeps: Sequence[str], count: int, out_dir: Path) -> list[Path]:
    """Videos of each sweep's adapted agent: the first `count` test episodes of its trial at the best lr
    (its lowest seed), in OUT_DIR/<sweep>/. Every sweep is checked before any video is written."""
    check_videos(count)
    chosen = []
    for sweep in sweeps:
        row = sweep_row(store, sweep)  # an unknown sweep fails here, naming the ones there are
        done = [t for t in trials(store, sweep) if t["lr"] == row["best_lr"] and t["test_eval"]]
        if row["status"] != "finished" or not done:
            raise UserError(
                f"sweep {sweep} is not finished; allowed: a finished sweep (its best lr's test evaluation)"
            )
        chosen.append((sweep, min(done, key=lambda t: t["seed"])))
    written: list[Path] = []
    for sweep, trial in chosen:
        resolution = int(store.get(trial["run"])["config"]["domain"]["resolution"])
        written += eval_videos(store, trial["test_eval"], count, Path(out_dir) / sweep, resolution)
    return written
