"""PyBullet procedural houses: the pretraining domain (16 goal categories)."""

from __future__ import annotations

from domains.pybullet_houses.generator import SPLITS, generate_house
from domains.sim import Camera, NavSim


def make_sim(camera: Camera) -> NavSim:
    from domains.pybullet_houses.sim import PyBulletHouseSim  # the only pybullet import

    return PyBulletHouseSim(camera)


__all__ = ["SPLITS", "generate_house", "make_sim"]
