"""Fixed episode manifests: the episodes every agent of a split is scored on, so that agents,
checkpoints and learning rates are compared pairwise on the same (house, start pose, goal).

Episode i of a split is the env's seeded episode `reset(seed=i)`; the manifest writes those
down (without rendering) and its digest travels with every evaluation, so a table can refuse to
pair runs scored on different episodes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

from domains.task import ObjectNavEnv


@dataclass(frozen=True)
class ManifestEpisode:
    episode: int  # index in the manifest
    seed: int  # the reset seed that draws it
    house: int  # house generator seed
    goal: str
    x: float
    y: float
    heading: int  # heading index on the motion lattice
    horizon: int  # degrees, positive looks down (the domain's start horizon)


def episode_manifest(env: ObjectNavEnv, episodes: int, first: int = 0) -> list[ManifestEpisode]:
    """Episodes `first`..`episodes`-1 of the env's split (all of the first `episodes` by default):
    episode i is `reset(seed=i)`'s, whoever draws it, so parts drawn apart join into the whole."""
    out = []
    for i in range(first, episodes):
        ep = env.preview(i)
        out.append(
            ManifestEpisode(
                i,
                i,
                env.house_seed(ep.house_index),
                ep.goal,
                round(ep.start.x, 4),
                round(ep.start.y, 4),
                ep.start.heading,
                ep.start.horizon,
            )
        )
    return out


def manifest_digest(episodes: list[ManifestEpisode]) -> str:
    """A short content hash: equal digests mean the same episodes in the same order."""
    blob = json.dumps([asdict(e) for e in episodes], sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
