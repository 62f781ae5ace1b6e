"""Playing seeded episodes: open a domain's env, run an agent through episodes, summarise them.

Torch-free and registry-free: reference agents (`transfer eval --agent`), renders and trained
policies (transfer.jobs.evaluation) all play through here, so every agent meets the same episodes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from domains.expert import NoPlan
from domains.metrics import EpisodeRecord, summarize
from domains.registry import DomainError, check_split, domain_spec
from domains.sim import SimUnavailable
from domains.spec import House
from domains.task import EpisodeError, ObjectNavEnv
from transfer.errors import EvalIncomplete, UserError
from transfer.jobs.agents import AGENTS, Agent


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


def open_env(
    domain: str,
    split: str,
    resolution: int | None = None,
    house: int | None = None,
    house_spec: House | None = None,
    goals: tuple[str, ...] | None = None,
    observation: str = "rgb",
) -> ObjectNavEnv:
    try:
        spec = domain_spec(domain, resolution, goals)
        check_split(spec, split, house)
        return ObjectNavEnv(spec, split, house=house, house_spec=house_spec, observation=observation)
    except (DomainError, SimUnavailable, ValueError) as e:
        raise UserError(str(e)) from None


def run_episode(
    env: ObjectNavEnv, agent: Agent, seed: int, on_step: Callable[[dict, int], None] | None = None
) -> EpisodeRecord:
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


def evaluate(
    domain: str,
    agent: str,
    split: str = "val",
    episodes: int = 50,
    resolution: int | None = None,
    seed: int = 0,
    on_episode: Callable[[int, EpisodeRecord], None] | None = None,
    goals: tuple[str, ...] | None = None,
) -> EvalResult:
    """Score an agent on `episodes` seeded episodes (seed, seed+1, ...) of a split."""
    if episodes < 1:
        raise UserError(f"episodes must be at least 1, got {episodes}")
    if seed < 0:
        raise UserError(f"seed must be at least 0, got {seed}")
    return evaluate_agent(
        domain, make_agent(agent, seed), split, episodes, resolution, seed, on_episode, goals
    )


def evaluate_agent(
    domain: str,
    actor: Agent,
    split: str,
    episodes: int,
    resolution: int | None = None,
    seed: int = 0,
    on_episode: Callable[[int, EpisodeRecord], None] | None = None,
    goals: tuple[str, ...] | None = None,
    env: ObjectNavEnv | None = None,
) -> EvalResult:
    """Score any agent object on seeded episodes: the same episodes for every agent. An `env`
    given (opened by the caller with the same arguments) is used and closed here."""
    env = env if env is not None else open_env(domain, split, resolution, goals=goals)
    records: list[EpisodeRecord] = []
    try:
        for i in range(episodes):
            try:
                records.append(run_episode(env, actor, seed + i))
            except Exception as e:  # one episode's failure must not throw away the ones that finished
                reason = str(e).splitlines()[0] if str(e) else type(e).__name__
                raise EvalIncomplete(
                    i, seed + i, reason, records, summarize(records, env.actions) if records else None
                ) from None
            if on_episode:
                on_episode(i, records[-1])
    finally:
        env.close()
    return EvalResult(domain, split, actor.name, summarize(records, env.actions), records)
