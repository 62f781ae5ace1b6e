"""The one place that wires domains, agents, files and (later) the run registry together.

Each CLI command calls one function here; library code below never prints or exits.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from domains.expert import NoPlan
from domains.metrics import EpisodeRecord, summarize
from domains.registry import DomainError, check_split, domain_spec
from domains.sim import SimUnavailable
from domains.spec import House, SpecError
from domains.task import EpisodeError, ObjectNavEnv
from transfer.agents import AGENTS, Agent
from transfer.config import SEG_CNN_WEIGHTS, SEM_CNN_WEIGHTS  # noqa: F401 - the CLI's defaults for `transfer backbone --out`
from transfer.errors import UserError
from transfer.io import atomic_write_bytes

from transfer.report.pictures import draw_topdown, frame_strip, save_frames

__all__ = ["UserError", "domain_gap", "evaluate", "eval_run", "export_house", "list_runs", "pretrain", "render", "resolve_config", "resume"]


def list_runs(db: Path, kind: str | None = None, checkpoints: bool = False) -> list[dict]:
    """Every run in the registry, crashed ones marked as such; with each run's checkpoints if asked."""
    from transfer.runs.store import RunStore

    if not Path(db).exists():
        return []
    store = RunStore.open(db)
    rows = store.list_runs(kind)  # type: ignore[arg-type]
    if checkpoints:
        for r in rows:
            r["checkpoints"] = [{"step": c["step"], "path": c["path"]} for c in store.checkpoints(r["id"])]
    return rows


def __getattr__(name: str):  # noqa: ANN202 - training pulls in torch: only when asked for
    if name in ("pretrain", "resume", "eval_run", "resolve_config", "MODELS", "check_scale_out", "check_resume"):
        from transfer import training

        return getattr(training, name)
    if name == "pretrain_backbone":
        from transfer import visual_pretraining

        def checked(out: Path, **kw):  # noqa: ANN202 - fail on a bad --out before minutes of rendering
            _check_out(Path(out), folder=False)
            return visual_pretraining.pretrain_backbone(Path(out), **kw)

        return checked
    if name == "distill_backbone":
        from transfer import distill

        def checked_distill(out: Path, **kw):  # noqa: ANN202 - fail on a bad --out before minutes of rendering
            _check_out(Path(out), folder=False)
            return distill.distill_backbone(Path(out), **kw)

        return checked_distill
    raise AttributeError(name)


@dataclass(frozen=True)
class EvalResult:
    domain: str
    split: str
    agent: str
    summary: dict
    records: list[EpisodeRecord]

    def to_json(self) -> dict:
        return {"domain": self.domain, "split": self.split, "agent": self.agent, "metrics": self.summary}


def make_agent(name: str, seed: int = 0) -> Agent:
    if name not in AGENTS:
        raise UserError(f"unknown agent {name!r}; allowed: {', '.join(AGENTS)}")
    return AGENTS[name](seed=seed) if name == "random" else AGENTS[name]()


def open_env(domain: str, split: str, resolution: int | None = None, house: int | None = None, house_spec: House | None = None,
             goals: tuple[str, ...] | None = None, observation: str = "rgb") -> ObjectNavEnv:
    try:
        spec = domain_spec(domain, resolution, goals)
        check_split(spec, split, house)
        return ObjectNavEnv(spec, split, house=house, house_spec=house_spec, observation=observation)  # type: ignore[arg-type] - the env checks it
    except (DomainError, SimUnavailable, ValueError) as e:
        raise UserError(str(e)) from None


def run_episode(env: ObjectNavEnv, agent: Agent, seed: int, on_step: Callable[[dict, int], None] | None = None) -> EpisodeRecord:
    """One seeded episode; the seed fixes house, goal and start, so agents meet the same episodes."""
    try:
        obs, _ = env.reset(seed=seed)
        shortest_path, shortest_length = env.reference()
    except (EpisodeError, NoPlan) as e:
        raise UserError(str(e)) from None
    agent.reset(env)
    if on_step:
        on_step(obs, -1)
    done = False
    while not done:
        action = agent.act(obs, env)
        obs, _, terminated, truncated, _ = env.step(action)
        if on_step:
            on_step(obs, action)
        done = terminated or truncated
    ep = env.episode
    return EpisodeRecord(
        success=ep.success,
        length=ep.steps,
        path_length=ep.path_length,
        shortest_path=shortest_path,
        shortest_length=shortest_length,
        positions=tuple(ep.positions),
        invalid=ep.invalid,
        actions=tuple(ep.actions),
        goal=ep.goal,
        house=env.house_seed(ep.house_index),
    )


def evaluate(domain: str, agent: str, split: str = "val", episodes: int = 50, resolution: int | None = None, seed: int = 0,
             on_episode: Callable[[int, EpisodeRecord], None] | None = None, goals: tuple[str, ...] | None = None) -> EvalResult:
    """Score an agent on `episodes` seeded episodes (seed, seed+1, ...) of a split."""
    if episodes < 1:
        raise UserError(f"episodes must be at least 1, got {episodes}")
    if seed < 0:
        raise UserError(f"seed must be at least 0, got {seed}")
    return evaluate_agent(domain, make_agent(agent, seed), split, episodes, resolution, seed, on_episode, goals)


def evaluate_agent(domain: str, actor: Agent, split: str, episodes: int, resolution: int | None = None, seed: int = 0,
                   on_episode: Callable[[int, EpisodeRecord], None] | None = None, goals: tuple[str, ...] | None = None,
                   env: ObjectNavEnv | None = None) -> EvalResult:
    """Score any agent object on seeded episodes: the same episodes for every agent. An `env`
    given (opened by the caller with the same arguments) is used and closed here."""
    env = env if env is not None else open_env(domain, split, resolution, goals=goals)
    records = []
    try:
        for i in range(episodes):
            records.append(run_episode(env, actor, seed + i))
            if on_episode:
                on_episode(i, records[-1])
    finally:
        env.close()
    return EvalResult(domain, split, actor.name, summarize(records, env.actions), records)


@dataclass(frozen=True)
class RenderResult:
    out: Path
    frames: list[Path]
    strip: Path
    topdown: Path
    record: EpisodeRecord


def _check_out(out: Path, folder: bool) -> None:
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


def render(domain: str, out: Path, house: int | None = 0, split: str = "val", agent: str = "expert", resolution: int | None = None,
           seed: int = 0, house_json: Path | None = None, goals: tuple[str, ...] | None = None) -> RenderResult:
    """One episode in one house: egocentric frames, a contact sheet and a top-down map, as PNG.

    Everything is written to a temporary folder beside `out` and moved in at the end, so an
    interrupted render leaves nothing half-written in `out`.
    """
    spec = load_house(house_json) if house_json else None
    if seed < 0:
        raise UserError(f"seed must be at least 0, got {seed}")
    out = Path(out)
    _check_out(out, folder=True)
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
            draw_topdown(scene.house, poses, tmp / "topdown.png",
                         goal_category=record.goal, success=record.success, free=scene.grid.free, free_origin=scene.grid.origin, free_cell=scene.grid.cell)
            (tmp / "house.json").write_text(scene.house.to_json())
            out.mkdir(exist_ok=True)
            # frames/ is replaced whole, so no frame of an earlier, longer episode survives.
            shutil.rmtree(out / "frames", ignore_errors=True)
            for item in tmp.iterdir():
                item.replace(out / item.name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    finally:
        env.close()
    return RenderResult(out, [out / "frames" / p.name for p in written], out / "frames.png", out / "topdown.png", record)


def domain_gap(category: str, out: Path, domains: tuple[str, ...] = ("pybullet-houses", "sapien-scenes"), resolution: int = 128, split: str = "val") -> Path:
    """One picture of the visual gap: per domain, a view halfway along the expert's last view
    of `category`, side by side, as PNG."""
    from domains.spec import GOAL_CATEGORIES

    if category not in GOAL_CATEGORIES:
        raise UserError(f"unknown category {category!r}; allowed: {', '.join(GOAL_CATEGORIES)}")
    frames, labels = [], []
    for name in domains:
        env = open_env(name, split, resolution)
        try:
            if category not in env.domain.goal_categories:
                raise UserError(f"{category} is not a goal of {name}; allowed: {', '.join(env.domain.goal_categories)}")
            seed = next((s for s in range(500) if env.preview(s).goal == category), None)
            if seed is None:
                raise UserError(f"no {category} episode in the first 500 seeds of {name}/{split}")
            shots: list[np.ndarray] = []
            run_episode(env, make_agent("expert"), seed, on_step=lambda obs, a: shots.append(obs["rgb"]))
            frames += [shots[len(shots) // 2], shots[-1]]
            labels += [f"{name}: on the way", f"{name}: {category}"]
        finally:
            env.close()
    _check_out(Path(out), folder=False)
    return frame_strip(frames, Path(out), columns=2, scale=max(1, 256 // resolution), labels=labels)


def export_house(domain: str, split: str, house: int, out: Path) -> Path:
    """Write the spec of a generated house as JSON, atomically."""
    _check_out(Path(out), folder=False)
    try:
        spec = domain_spec(domain)
        check_split(spec, split, house)
    except DomainError as e:
        raise UserError(str(e)) from None
    return atomic_write_bytes(Path(out), spec.generate(spec.house_seed(split, house), split).to_json().encode())
