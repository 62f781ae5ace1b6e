"""Seed -> scene spec for the SAPIEN target domain (pure: numpy only).

Its own layout distribution, apart from the PyBullet houses: open-plan apartments, one larger
footprint split into 2-4 zones joined by wide openings (1.6-2.6 m), denser seating and plants,
and its own palettes (darker floors, saturated walls, a tinted object palette). It speaks the
same spec language, so collisions, geodesics, the expert and the metrics are the same code.
"""

from __future__ import annotations

import numpy as np

from domains.assets import Palette
from domains.layout import Style, assemble_house, room_kinds, split_rooms
from domains.spec import House

SPLITS: dict[str, tuple[int, int]] = {
    "train": (1_000_000, 1_050_000),
    "val": (1_050_000, 1_050_500),
    "test": (1_050_500, 1_051_000),
}
WALL_HEIGHT = 2.7
# A warm colour grade over every object, on top of its own floors and walls.
PALETTE = Palette(gain=0.7, bias=(0.14, 0.06, -0.03), jitter=0.1)

FLOORS = [(0.3, 0.2, 0.14), (0.55, 0.55, 0.55), (0.9, 0.88, 0.84), (0.42, 0.3, 0.2), (0.25, 0.27, 0.3)]
WALLS = [(0.2, 0.45, 0.48), (0.7, 0.4, 0.3), (0.2, 0.25, 0.4), (0.92, 0.88, 0.75), (0.5, 0.55, 0.35)]

RECIPES: dict[str, list[tuple[str, str, str, float]]] = {
    "LivingRoom": [
        ("Sofa", "goal", "wall", 0.95),
        ("Sofa", "goal", "wall", 0.3),
        ("TVStand", "furniture", "wall", 0.85),
        ("Television", "goal", "on:TVStand", 0.95),
        ("Table", "furniture", "free", 0.7),
        ("Chair", "goal", "free", 0.7),
        ("Chair", "goal", "free", 0.5),
        ("HousePlant", "goal", "free", 0.8),
        ("HousePlant", "goal", "free", 0.4),
        ("Shelf", "distractor", "wall", 0.5),
        ("FloorLamp", "distractor", "free", 0.6),
        ("Vase", "goal", "on", 0.5),
        ("Book", "distractor", "on", 0.5),
        ("BasketBall", "goal", "free", 0.2),
    ],
    "Kitchen": [
        ("Counter", "furniture", "wall", 0.95),
        ("Counter", "furniture", "wall", 0.4),
        ("Fridge", "distractor", "wall", 0.8),
        ("Table", "furniture", "free", 0.8),
        ("Chair", "goal", "free", 0.9),
        ("Chair", "goal", "free", 0.7),
        ("Chair", "goal", "free", 0.4),
        ("Apple", "goal", "on", 0.6),
        ("Bowl", "goal", "on", 0.5),
        ("Mug", "goal", "on", 0.5),
        ("HousePlant", "goal", "free", 0.5),
        ("GarbageCan", "goal", "free", 0.6),
    ],
    "Bedroom": [
        ("Bed", "goal", "wall", 0.98),
        ("Nightstand", "furniture", "wall", 0.9),
        ("AlarmClock", "goal", "on:Nightstand", 0.6),
        ("Dresser", "furniture", "wall", 0.5),
        ("Television", "goal", "on:Dresser", 0.4),
        ("Chair", "goal", "free", 0.4),
        ("HousePlant", "goal", "free", 0.5),
        ("Box", "distractor", "free", 0.3),
        ("BaseballBat", "goal", "free", 0.2),
    ],
    "Bathroom": [
        ("Toilet", "goal", "wall", 0.98),
        ("SinkCabinet", "furniture", "wall", 0.9),
        ("SprayBottle", "goal", "on:SinkCabinet", 0.4),
        ("HousePlant", "goal", "free", 0.4),
        ("GarbageCan", "goal", "free", 0.5),
    ],
}


STYLE = Style(
    floors=FLOORS,
    walls=WALLS,
    wall_height=WALL_HEIGHT,
    palette=PALETTE,
    recipes=RECIPES,
    floor_jitter=0.05,
    wall_jitter=0.05,
    extra_door_p=0.6,
    door_width=(1.6, 2.6),
    gap=0.5,
)


def generate_scene(seed: int, split: str) -> House:
    """The apartment of a seed (same seed, same spec)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    rects = split_rooms(rng, n, area_per_room=(14.0, 24.0))
    kinds = room_kinds(rng, rects)
    if n >= 3 and "Bedroom" not in kinds:
        kinds[kinds.index("Kitchen")] = "Bedroom"
    return assemble_house(rng, seed, split, rects, kinds, STYLE)
