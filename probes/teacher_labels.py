"""What a kickstart teacher labels while a trained agent acts: how many of its labels are the Done
it gives once its search found no plan ("hopeless"), and how far into an episode that starts.

A kickstarted adaptation (`ppo.kickstart_coef`, `ppo.teacher`) trains the student toward the
teacher's action at every state the student visits. Since 424bae7 a teacher whose search finds no
plan labels Done for the rest of that episode. This plays a shipped agent (or `DB#RUN`'s latest
checkpoint) on `--episodes` episodes of a domain's split, sampling its own actions as it would in
training, asks the teacher for its label at each step, and counts the labels: hopeless Done,
any other Done, and the rest; the agent's own Done share beside them. Prints one JSON object.

    python probes/teacher_labels.py --agent pretrained:codebook-2m --domain sapien-scenes --episodes 20
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from registry_refs import load_agent

from transfer.config import observation_of
from transfer.jobs.episodes import open_env
from transfer.jobs.evaluation import PolicyAgent
from transfer.learn.teacher import TEACHERS, make_teacher


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--agent",
        default="pretrained:codebook-2m",
        help="a shipped agent, or DB#RUN for a run's latest checkpoint",
    )
    ap.add_argument("--domain", default="sapien-scenes", choices=["pybullet-houses", "sapien-scenes"])
    ap.add_argument("--split", default="train")
    ap.add_argument("--teacher", default="explorer", choices=list(TEACHERS))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="count at most this many steps of an episode (default: to its end)",
    )
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.agent, args.domain, args.episodes, args.max_steps = (
            "pretrained:codebook",
            "pybullet-houses",
            1,
            20,
        )
    with tempfile.TemporaryDirectory() as scratch:
        policy, resolution = load_agent(args.agent, Path(scratch))
    torch.manual_seed(0)
    env = open_env(args.domain, args.split, resolution, observation=observation_of(policy.cfg))
    agent = PolicyAgent(policy, seed=0)
    done_index = env.actions.index("Done")
    counts = {"hopeless_done": 0, "other_done": 0, "move_or_turn": 0}
    agent_done, steps, agreed, successes = 0, 0, 0, 0
    first_hopeless: list[int] = []  # the step each episode's teacher gave up at
    t0 = time.perf_counter()
    try:
        for i in range(args.episodes):
            obs, _ = env.reset(seed=i)
            agent.reset(env)
            agent.seed_episode(i)
            teacher, finished, gave_up = make_teacher(args.teacher), False, None
            while not finished:
                label = teacher.action(env)
                if label != done_index:
                    counts["move_or_turn"] += 1
                elif teacher.gave_up(env):
                    counts["hopeless_done"] += 1
                    gave_up = env.episode.steps if gave_up is None else gave_up
                else:
                    counts["other_done"] += 1
                action = agent.act(obs, env)
                agreed += action == label
                agent_done += action == done_index
                steps += 1
                obs, _, terminated, truncated, _ = env.step(action)
                finished = terminated or truncated or env.episode.steps == args.max_steps
            successes += bool(env.episode.success)
            if gave_up is not None:
                first_hopeless.append(gave_up)
    finally:
        env.close()
    out = {
        "agent": args.agent,
        "domain": args.domain,
        "split": args.split,
        "teacher": args.teacher,
        "episodes": args.episodes,
        "steps": steps,
        "agent_success_rate": successes / args.episodes,
        "label_shares": {k: round(v / steps, 4) for k, v in counts.items()},
        "agent_done_share": round(agent_done / steps, 4),
        "agreement": round(agreed / steps, 4),
        "episodes_given_up": len(first_hopeless),
        "given_up_at_steps": first_hopeless,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
