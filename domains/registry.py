"""Domains by name, and `make_env`: the one way to get an ObjectNav env.

Unknown names, splits and resolutions fail here, at construction, with the allowed values.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields, replace
from typing import Any

from domains.sim import Camera
from domains.spec import GOAL_CATEGORIES
from domains.task import OBSERVATIONS, SEMANTIC_DOMAINS, DomainSpec, EpisodeOptions, ObjectNavEnv, Reward


class DomainError(ValueError):
    """Bad domain arguments; the message is one line naming the allowed values."""


def _pybullet_houses() -> DomainSpec:
    from domains import pybullet_houses as d

    return DomainSpec(name="pybullet-houses", splits=d.SPLITS, generate=d.generate_house, make_sim=d.make_sim)


def _sapien_scenes() -> DomainSpec:
    from domains import sapien_scenes as d

    return DomainSpec(
        name="sapien-scenes",
        splits=d.SPLITS,
        generate=d.generate_scene,
        make_sim=d.make_sim,
        camera=d.CAMERA,
        goal_categories=d.GOAL_CATEGORIES,
    )


DOMAINS: dict[str, Callable[[], DomainSpec]] = {
    "pybullet-houses": _pybullet_houses,
    "sapien-scenes": _sapien_scenes,
}


def check_goals(goals: tuple[str, ...]) -> tuple[str, ...]:
    """A goal set must be a non-empty subset of the 16 pretraining categories, without repeats."""
    if not goals:
        raise DomainError(f"the goal set is empty; allowed: a subset of {', '.join(GOAL_CATEGORIES)}")
    unknown = [g for g in goals if g not in GOAL_CATEGORIES]
    if unknown:
        raise DomainError(
            f"unknown goal categor{'y' if len(unknown) == 1 else 'ies'} {', '.join(map(repr, unknown))}; allowed: {', '.join(GOAL_CATEGORIES)}"
        )
    if len(set(goals)) != len(goals):
        raise DomainError(f"the goal set {', '.join(goals)} names a category twice")
    return tuple(goals)


def domain_spec(name: str, resolution: int | None = None, goals: tuple[str, ...] | None = None) -> DomainSpec:
    if name not in DOMAINS:
        raise DomainError(f"unknown domain {name!r}; allowed: {', '.join(DOMAINS)}")
    spec = DOMAINS[name]()
    if goals is not None:
        spec = replace(spec, goal_categories=check_goals(tuple(goals)))
    if resolution is not None:
        if (
            not isinstance(resolution, int)
            or not Camera.MIN_RESOLUTION <= resolution <= Camera.MAX_RESOLUTION
        ):
            raise DomainError(
                f"resolution {resolution!r} px is not supported; allowed: integers {Camera.MIN_RESOLUTION} to {Camera.MAX_RESOLUTION}"
            )
        spec = replace(spec, camera=replace(spec.camera, resolution=resolution))
    return spec


def check_split(spec: DomainSpec, split: str, house: int | None = None) -> None:
    if split not in spec.splits:
        raise DomainError(f"unknown split {split!r}; allowed: {', '.join(spec.splits)}")
    lo, hi = spec.splits[split]
    if house is not None and not 0 <= house < hi - lo:
        raise DomainError(f"house {house} is out of range for split {split!r}; allowed: 0 to {hi - lo - 1}")


def make_env(
    name: str,
    split: str = "train",
    *,
    resolution: int | None = None,
    house: int | None = None,
    render_mode: str | None = None,
    goals: tuple[str, ...] | None = None,
    reward: Reward | None = None,
    observation: str = "rgb",
    episodes: EpisodeOptions = EpisodeOptions(),
) -> ObjectNavEnv:
    """An ObjectNav env of a registered domain. Seeding is gymnasium's: `env.reset(seed=...)`.

    `goals` narrows the domain's goal set (a subset of the 16 pretraining categories); `reward`
    replaces the domain's (the paper's) training reward; `episodes` sets how episodes are drawn
    and end (the defaults are an evaluation's).
    """
    spec = domain_spec(name, resolution, goals)
    if reward is not None:
        spec = replace(spec, reward=reward)
    check_split(spec, split, house)
    if observation not in OBSERVATIONS:
        raise DomainError(f"unknown observation {observation!r}; allowed: {', '.join(OBSERVATIONS)}")
    if observation == "semantic" and name not in SEMANTIC_DOMAINS:
        raise DomainError(
            f"domain {name} renders no semantic frames; allowed with observation semantic: {', '.join(SEMANTIC_DOMAINS)}"
        )
    return ObjectNavEnv(
        spec,
        split,
        house=house,
        render_mode=render_mode,
        observation=observation,
        episodes=episodes,
    )


def gym_env(name: str, split: str = "train", **options: Any) -> ObjectNavEnv:
    """gymnasium's entry point (`gymnasium.make("transfer/NAME-v0", ...)`): `make_env`'s keywords and
    `EpisodeOptions`' fields side by side, flat, as gymnasium clients pass options."""
    known = {f.name for f in fields(EpisodeOptions)}
    episodes = EpisodeOptions(**{k: options.pop(k) for k in list(options) if k in known})
    return make_env(name, split, episodes=episodes, **options)
