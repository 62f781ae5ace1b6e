"""Why does a trained agent fail: it never gets where Done would succeed, or it gets there and walks on?

Plays a run's checkpoint (and, in the same run, two references: the uniform random agent, and a
random walk that never calls Done, to the step limit) on the
split's manifest episodes and asks the env, before every action, whether Done would succeed from
that pose (privileged: the task's own success test). Per agent it prints the success rate, the
fraction of episodes that *reached* a success state, how often the agent calls Done in one and
out of one, and how much closer to the goal it got than where it started. An agent that reaches
success states often but seldom stops in them has a recognition problem (features, Done timing);
one that seldom reaches them has a navigation one. Prints JSON.

    python probes/stop_diagnosis.py --db runs.db --run RUN --episodes 50
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass

import numpy as np

from domains.task import ACTIONS, ObjectNavEnv
from transfer.config import observation_of
from transfer.jobs.agents import Agent, RandomAgent
from transfer.jobs.episodes import evaluate_agent, open_env
from transfer.jobs.evaluation import PolicyAgent, load_run_policy
from transfer.runs.store import RunStore

DONE = ACTIONS.index("Done")


class RandomWalk:
    """Uniform over every action but Done: how often undirected wandering passes a success state."""

    name = "random_walk"

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)
        self._moves = [i for i in range(len(ACTIONS)) if i != DONE]

    def reset(self, env: ObjectNavEnv) -> None:
        pass

    def act(self, obs: dict, env: ObjectNavEnv) -> int:
        return int(self._rng.choice(self._moves))


@dataclass
class Episode:
    start_distance: float
    steps: int = 0
    success_steps: int = 0  # steps taken from a pose where Done would have succeeded
    done_in_success: int = 0
    done_elsewhere: int = 0
    min_distance: float = float("inf")
    reached_at_end: bool = False


class Watched:
    """Wraps an agent: before each of its actions, records whether Done would succeed there."""

    def __init__(self, inner: Agent) -> None:
        self.inner, self.name, self.episodes = inner, inner.name, []

    def reset(self, env: ObjectNavEnv) -> None:
        if hasattr(
            self.inner, "seed_episode"
        ):  # a trained policy: manifest episode i on its own stream, as `transfer eval` plays it
            self.inner.seed_episode(len(self.episodes))
        self.inner.reset(env)
        self.episodes.append(Episode(start_distance=env.episode.distance))

    def act(self, obs: dict, env: ObjectNavEnv) -> int:
        e, ok = self.episodes[-1], env.would_succeed()
        action = self.inner.act(obs, env)
        e.steps += 1
        e.success_steps += ok
        e.min_distance = min(e.min_distance, env.episode.distance)
        if action == DONE:
            e.done_in_success += ok
            e.done_elsewhere += not ok
        return action

    def finish(self, env: ObjectNavEnv) -> None:
        """The pose after the last action (a truncated episode's, say) counts as reached too."""
        e = self.episodes[-1]
        e.reached_at_end = env.would_succeed()
        e.min_distance = min(e.min_distance, env.episode.distance)


def diagnose(
    agent: Agent, domain: str, split: str, episodes: int, resolution: int, observation: str = "rgb"
) -> dict:
    watched = Watched(agent)
    env = open_env(domain, split, resolution, observation=observation)  # an oracle agent's privileged frames
    result = evaluate_agent(
        domain,
        watched,
        split,
        episodes,
        resolution,
        env=env,
        on_episode=lambda i, record: watched.finish(env),
    )
    eps = watched.episodes
    success_steps = sum(e.success_steps for e in eps)
    other_steps = sum(e.steps - e.success_steps for e in eps)
    reached = [e.success_steps > 0 or e.reached_at_end for e in eps]
    return {
        "agent": agent.name,
        "episodes": len(eps),
        "success_rate": result.summary["success_rate"],
        "mean_length": float(np.mean([e.steps for e in eps])),
        "reached_success_state": float(np.mean(reached)),
        "success_given_reached": float(np.mean([r.success for r, hit in zip(result.records, reached) if hit]))
        if any(reached)
        else None,
        "p_done_in_success_state": sum(e.done_in_success for e in eps) / success_steps
        if success_steps
        else None,
        "p_done_elsewhere": sum(e.done_elsewhere for e in eps) / other_steps if other_steps else None,
        "mean_start_distance_m": float(np.mean([e.start_distance for e in eps])),
        "mean_closest_distance_m": float(np.mean([e.min_distance for e in eps])),
        "entered_reach_region": float(np.mean([e.min_distance == 0.0 for e in eps])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--db", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--checkpoint", default="latest")
    ap.add_argument("--split", default="val")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.episodes = 2
    policy, cfg, step = load_run_policy(RunStore.open(args.db), args.run, args.checkpoint)
    d = cfg.domain
    rows = [
        diagnose(
            PolicyAgent(policy), d.name, args.split, args.episodes, d.resolution, observation_of(cfg.model)
        ),
        diagnose(RandomAgent(), d.name, args.split, args.episodes, d.resolution),
        diagnose(RandomWalk(), d.name, args.split, args.episodes, d.resolution),
    ]
    print(json.dumps({"run": args.run, "step": step, "split": args.split, "agents": rows}))


if __name__ == "__main__":
    main()
