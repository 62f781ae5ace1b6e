"""Schedule math: the staged rollout length and where rollouts begin."""

from __future__ import annotations


def rollout_length(stages: tuple[tuple[int, int], ...] | list, step: int) -> int:
    """The staged rollout length (the paper's 32 -> 64 -> 128 warm-up) at env step `step`."""
    done = 0
    for length, steps in stages:
        if steps == 0 or step < done + steps:
            return int(length)
        done += steps
    return int(stages[-1][0])


def rollout_start_at(stages: tuple[tuple[int, int], ...] | list, num_envs: int, step: int) -> int:
    """The first env step at or after `step` that a rollout begins at, each rollout being
    `rollout_length * num_envs` steps (one process, or ranks the straggler rule did not cut short).
    The trainer keys the lr to a rollout's start (ppo.trainer.phase_lr), so a schedule pair at
    1,000,000 and a branch at the checkpoint of 1,001,472 change the lr of the very same updates."""
    at = 0
    while at < step:
        at += rollout_length(stages, at) * num_envs
    return at
