"""The one place that wires domains, agents, files and (later) the run registry together.

Each CLI command calls one function here; library code below never prints or exits.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from domains.metrics import EpisodeRecord, summarize
from domains.registry import DomainError, check_split, domain_spec
from domains.spec import House, SpecError
from domains.task import EpisodeError, ObjectNavEnv
from transfer.agents import AGENTS, Agent
from transfer.errors import UserError
from transfer.report.pictures import draw_topdown, frame_strip, save_frames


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


def open_env(domain: str, split: str, resolution: int | None = None, house: int | None = None, house_spec: House | None = None) -> ObjectNavEnv:
    try:
        spec = domain_spec(domain, resolution)
        check_split(spec, split, house)
    except DomainError as e:
        raise UserError(str(e)) from None
    return ObjectNavEnv(spec, split, house=house, house_spec=house_spec)


def run_episode(env: ObjectNavEnv, agent: Agent, seed: int, on_step: Callable[[dict, int], None] | None = None) -> EpisodeRecord:
    """One seeded episode; the seed fixes house, goal and start, so agents meet the same episodes."""
    try:
        obs, _ = env.reset(seed=seed)
    except EpisodeError as e:
        raise UserError(str(e)) from None
    shortest_path, shortest_length = env.reference()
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
             on_episode: Callable[[int, EpisodeRecord], None] | None = None) -> EvalResult:
    """Score an agent on `episodes` seeded episodes (seed, seed+1, ...) of a split."""
    if episodes < 1:
        raise UserError(f"episodes must be at least 1, got {episodes}")
    env = open_env(domain, split, resolution)
    actor = make_agent(agent, seed)
    records = []
    try:
        for i in range(episodes):
            records.append(run_episode(env, actor, seed + i))
            if on_episode:
                on_episode(i, records[-1])
    finally:
        env.close()
    return EvalResult(domain, split, agent, summarize(records, env.actions), records)


@dataclass(frozen=True)
class RenderResult:
    out: Path
    frames: list[Path]
    strip: Path
    topdown: Path
    record: EpisodeRecord


def load_house(path: Path) -> House:
    try:
        return House.from_json(Path(path).read_text())
    except OSError as e:
        raise UserError(f"cannot read house JSON {path}: {e.strerror}") from None
    except SpecError as e:
        raise UserError(str(e)) from None


def render(domain: str, out: Path, house: int | None = 0, split: str = "val", agent: str = "expert", resolution: int | None = None,
           seed: int = 0, house_json: Path | None = None) -> RenderResult:
    """One episode in one house: egocentric frames, a contact sheet and a top-down map, as PNG.

    Everything is written to a temporary folder beside `out` and moved in at the end, so an
    interrupted render leaves nothing half-written in `out`.
    """
    spec = load_house(house_json) if house_json else None
    env = open_env(domain, split, resolution, house=None if spec else house, house_spec=spec)
    frames, labels, poses = [], [], []

    def keep(obs: dict, action: int) -> None:
        pose = env.episode.pose
        frames.append(obs["rgb"])
        labels.append("start" if action < 0 else env.actions[action])
        poses.append((pose.x, pose.y, float(pose.heading * env.domain.motion.turn_deg)))

    try:
        record = run_episode(env, make_agent(agent, seed), seed, on_step=keep)
        scene = env.scene
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
        try:
            save_frames(frames, tmp / "frames")
            frame_strip(frames, tmp / "frames.png", labels=labels)
            draw_topdown(scene.house, poses, tmp / "topdown.png",
                         goal_category=record.goal, success=record.success, free=scene.grid.free, free_origin=scene.grid.origin, free_cell=scene.grid.cell)
            (tmp / "house.json").write_text(scene.house.to_json())
            out.mkdir(exist_ok=True)
            for item in sorted(tmp.rglob("*")):
                if item.is_file():
                    dest = out / item.relative_to(tmp)
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    item.replace(dest)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    finally:
        env.close()
    return RenderResult(out, sorted((out / "frames").glob("*.png")), out / "frames.png", out / "topdown.png", record)


def export_house(domain: str, split: str, house: int, out: Path) -> Path:
    """Write the spec of a generated house as JSON, atomically."""
    from transfer.report.pictures import atomic_write_bytes

    try:
        spec = domain_spec(domain)
        check_split(spec, split, house)
    except DomainError as e:
        raise UserError(str(e)) from None
    lo, _ = spec.splits[split]
    return atomic_write_bytes(Path(out), spec.generate(lo + house, split).to_json().encode())
