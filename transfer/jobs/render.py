"""Pictures and houses, torch-free: one episode rendered (`transfer render`), the visual gap between
the domains (`transfer gap`), a generated house's spec (`transfer house`), and the `--out` check
every command that writes a file or folder makes first."""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from domains.metrics import EpisodeRecord
from domains.registry import DomainError, check_split, domain_spec
from domains.spec import GOAL_CATEGORIES, House, SpecError
from transfer.errors import UserError
from transfer.io import atomic_write_bytes
from transfer.jobs.episodes import make_agent, open_env, run_episode
from transfer.jobs.videos import draw_episode
from transfer.report.pictures import draw_topdown, frame_strip, save_frames


@dataclass(frozen=True)
class RenderResult:
    out: Path
    frames: list[Path]
    strip: Path
    topdown: Path
    record: EpisodeRecord


def check_out(out: Path, folder: bool) -> None:
    """Fail before any work if `out` cannot be the output folder (or file)."""
    if folder and out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder; allowed: a folder or a new path")
    if not folder and out.is_dir():
        raise UserError(f"--out {out} is a folder; allowed: a file path")
    parent = next((p for p in out.parents if p.exists()), Path("."))
    if not parent.is_dir():
        raise UserError(f"--out {out}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"--out {out}: {parent} is not writable")


def load_house(path: Path) -> House:
    try:
        return House.from_json(Path(path).read_text())
    except OSError as e:
        raise UserError(f"cannot read house JSON {path}: {e.strerror}") from None
    except SpecError as e:
        raise UserError(str(e)) from None


def render(
    domain: str,
    out: Path,
    house: int | None = 0,
    split: str = "val",
    agent: str = "expert",
    resolution: int | None = None,
    seed: int = 0,
    house_json: Path | None = None,
    goals: tuple[str, ...] | None = None,
    video: bool = False,
) -> RenderResult:
    """One episode in one house: egocentric frames, a contact sheet and a top-down map, as PNG;
    with `video`, also episode.mp4 and episode.gif (transfer.jobs.videos).

    Everything is written to a temporary folder beside `out` and moved in at the end, so an
    interrupted render leaves nothing half-written in `out`.
    """
    spec = load_house(house_json) if house_json else None
    if seed < 0:
        raise UserError(f"seed must be at least 0, got {seed}")
    out = Path(out)
    check_out(out, folder=True)
    env = open_env(domain, split, resolution, house=None if spec else house, house_spec=spec, goals=goals)
    frames, labels, poses = [], [], []

    def keep(obs: dict, action: int) -> None:
        pose = env.episode.pose
        frames.append(obs["rgb"])
        labels.append("start" if action < 0 else env.actions[action])
        poses.append((pose.x, pose.y, float(pose.heading * env.domain.motion.turn_deg)))

    try:
        try:
            record = run_episode(env, make_agent(agent, seed), seed, on_step=keep)
        except UserError as e:
            raise UserError(f"{house_json}: {e}" if house_json else str(e)) from None
        scene = env.scene
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
        try:
            written = save_frames(frames, tmp / "frames")
            frame_strip(frames, tmp / "frames.png", labels=labels)
            draw_topdown(
                scene.house,
                poses,
                tmp / "topdown.png",
                goal_category=record.goal,
                success=record.success,
                free=scene.grid.free,
                free_origin=scene.grid.origin,
                free_cell=scene.grid.cell,
            )
            (tmp / "house.json").write_text(scene.house.to_json())
            if video:
                title = f"{agent} in house {scene.house.seed} ({split})"
                draw_episode(
                    scene, frames, poses, labels[1:], record.goal, record.success, tmp / "episode", title
                )
            out.mkdir(exist_ok=True)
            # frames/ is replaced whole, so no frame of an earlier, longer episode survives.
            shutil.rmtree(out / "frames", ignore_errors=True)
            for item in tmp.iterdir():
                item.replace(out / item.name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    finally:
        env.close()
    return RenderResult(
        out, [out / "frames" / p.name for p in written], out / "frames.png", out / "topdown.png", record
    )


def domain_gap(
    category: str,
    out: Path,
    domains: tuple[str, ...] = ("pybullet-houses", "sapien-scenes"),
    resolution: int = 128,
    split: str = "val",
) -> Path:
    """One picture of the visual gap: per domain, a view halfway along the expert's last view
    of `category`, side by side, as PNG."""
    if category not in GOAL_CATEGORIES:
        raise UserError(f"unknown category {category!r}; allowed: {', '.join(GOAL_CATEGORIES)}")
    frames, labels = [], []
    for name in domains:
        env = open_env(name, split, resolution)
        try:
            if category not in env.domain.goal_categories:
                raise UserError(
                    f"{category} is not a goal of {name}; allowed: {', '.join(env.domain.goal_categories)}"
                )
            seed = next((s for s in range(500) if env.preview(s).goal == category), None)
            if seed is None:
                raise UserError(f"no {category} episode in the first 500 seeds of {name}/{split}")
            shots: list[np.ndarray] = []
            run_episode(env, make_agent("expert"), seed, on_step=lambda obs, a: shots.append(obs["rgb"]))  # noqa: B023 - called within this iteration
            frames += [shots[len(shots) // 2], shots[-1]]
            labels += [f"{name}: on the way", f"{name}: {category}"]
        finally:
            env.close()
    check_out(Path(out), folder=False)
    return frame_strip(frames, Path(out), columns=2, scale=max(1, 256 // resolution), labels=labels)


def export_house(domain: str, split: str, house: int, out: Path) -> Path:
    """Write the spec of a generated house as JSON, atomically."""
    check_out(Path(out), folder=False)
    try:
        spec = domain_spec(domain)
        check_split(spec, split, house)
    except DomainError as e:
        raise UserError(str(e)) from None
    return atomic_write_bytes(
        Path(out), spec.generate(spec.house_seed(split, house), split).to_json().encode()
    )
