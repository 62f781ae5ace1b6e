"""Seed -> house spec for the PyBullet pretraining domain (pure: numpy only).

Layout distribution: a rectangular footprint split recursively into 1-6 rooms (binary space
partition), rooms joined by doorways along a random spanning tree, each room furnished by
its kind. Splits are disjoint seed ranges, so a house is named by (split, index).
"""

from __future__ import annotations

import numpy as np

from domains.assets import Palette
from domains.layout import Style, assemble_house, room_kinds, split_rooms
from domains.spec import House

SPLITS: dict[str, tuple[int, int]] = {
    "train": (0, 100_000),
    "val": (100_000, 101_000),
    "test": (101_000, 102_000),
}
WALL_HEIGHT = 2.5
PALETTE = Palette()

FLOORS = [
    (0.62, 0.47, 0.32),
    (0.75, 0.72, 0.66),
    (0.45, 0.45, 0.48),
    (0.82, 0.78, 0.7),
    (0.5, 0.35, 0.25),
    (0.7, 0.7, 0.75),
]
WALLS = [
    (0.92, 0.9, 0.85),
    (0.8, 0.85, 0.9),
    (0.88, 0.82, 0.7),
    (0.75, 0.8, 0.72),
    (0.95, 0.95, 0.95),
    (0.85, 0.75, 0.75),
]

# (category, role, how, probability): how is "wall", "free" or "on" (a random support placed earlier).
RECIPES: dict[str, list[tuple[str, str, str, float]]] = {
    "LivingRoom": [
        ("Sofa", "goal", "wall", 0.9),
        ("TVStand", "furniture", "wall", 0.8),
        ("Television", "goal", "on:TVStand", 0.95),
        ("Table", "furniture", "free", 0.8),
        ("Laptop", "goal", "on", 0.4),
        ("Vase", "goal", "on", 0.4),
        ("Bowl", "goal", "on", 0.3),
        ("HousePlant", "goal", "free", 0.6),
        ("Chair", "goal", "free", 0.5),
        ("FloorLamp", "distractor", "free", 0.5),
        ("Shelf", "distractor", "wall", 0.4),
        ("Book", "distractor", "on", 0.4),
        ("BasketBall", "goal", "free", 0.2),
    ],
    "Kitchen": [
        ("Counter", "furniture", "wall", 0.95),
        ("Fridge", "distractor", "wall", 0.7),
        ("Table", "furniture", "free", 0.6),
        ("Chair", "goal", "free", 0.6),
        ("Chair", "goal", "free", 0.4),
        ("Apple", "goal", "on", 0.7),
        ("Bowl", "goal", "on", 0.5),
        ("Mug", "goal", "on", 0.6),
        ("SprayBottle", "goal", "on", 0.4),
        ("GarbageCan", "goal", "free", 0.7),
        ("HousePlant", "goal", "free", 0.3),
        ("Box", "distractor", "free", 0.3),
    ],
    "Bedroom": [
        ("Bed", "goal", "wall", 0.95),
        ("Nightstand", "furniture", "wall", 0.8),
        ("AlarmClock", "goal", "on:Nightstand", 0.8),
        ("Dresser", "furniture", "wall", 0.6),
        ("Vase", "goal", "on", 0.3),
        ("Laptop", "goal", "on", 0.3),
        ("Mug", "goal", "on", 0.2),
        ("BaseballBat", "goal", "free", 0.35),
        ("BasketBall", "goal", "free", 0.35),
        ("HousePlant", "goal", "free", 0.3),
        ("GarbageCan", "goal", "free", 0.3),
        ("Chair", "goal", "free", 0.3),
        ("Box", "distractor", "free", 0.3),
    ],
    "Bathroom": [
        ("Toilet", "goal", "wall", 0.95),
        ("SinkCabinet", "furniture", "wall", 0.8),
        ("SprayBottle", "goal", "on:SinkCabinet", 0.5),
        ("GarbageCan", "goal", "free", 0.6),
        ("HousePlant", "goal", "free", 0.2),
    ],
}


STYLE = Style(floors=FLOORS, walls=WALLS, wall_height=WALL_HEIGHT, palette=PALETTE, recipes=RECIPES)


def generate_house(seed: int, split: str) -> House:
    """The house of a seed. Same seed, same house, on every machine (numpy's PCG64)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    rects = split_rooms(rng, n)
    kinds = room_kinds(rng, rects)
    return assemble_house(rng, seed, split, rects, kinds, STYLE)
