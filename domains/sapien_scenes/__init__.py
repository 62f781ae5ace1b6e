"""SAPIEN-rendered apartments: the target domain, with the paper's reduced Habitat goal set."""

from __future__ import annotations

from domains.sapien_scenes.generator import SPLITS, generate_scene
from domains.sim import Camera, NavSim

# The paper's Habitat ObjectNav subset of the 16 pretraining categories.
GOAL_CATEGORIES: tuple[str, ...] = ("Bed", "Chair", "HousePlant", "Sofa", "Television", "Toilet")
# Habitat's ObjectNav camera: 0.88 m high, 79 degree field of view (square frames here).
CAMERA = Camera(height=0.88, vfov_deg=79.0)


def make_sim(camera: Camera) -> NavSim:
    from domains.sapien_scenes.sim import SapienSceneSim  # the only sapien import

    return SapienSceneSim(camera)


__all__ = ["CAMERA", "GOAL_CATEGORIES", "SPLITS", "generate_scene", "make_sim"]
