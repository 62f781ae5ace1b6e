"""Hand-built houses the tests share."""

from __future__ import annotations

import numpy as np

from domains.assets import Palette, build_parts
from domains.layout import room_walls
from domains.spec import House, ObjectSpec, Room, Wall, object_aabb


def closet_house() -> House:
    """A bed shut in a closet with no door, in a 9 x 6 m bedroom: no start can see the goal."""
    room = Room(
        id=0, kind="Bedroom", x0=0, y0=0, x1=9, y1=6, floor_color=(0.5, 0.4, 0.3), wall_color=(0.9, 0.9, 0.9)
    )
    bed = ObjectSpec(
        id=0,
        category="Bed",
        role="goal",
        position=(5.5, 3.0, 0.0),
        parts=build_parts("Bed", np.random.default_rng(0), Palette()),
    )
    (x0, y0, _), (x1, y1, _) = object_aabb(bed)
    g, t, grey = 0.25, 0.1, (0.3, 0.3, 0.3)  # too tight for the agent's 0.18 m radius inside
    closet = [
        Wall(x0=x0 - g - t, y0=y0 - g - t, x1=x1 + g + t, y1=y0 - g, height=2.5, color=grey),
        Wall(x0=x0 - g - t, y0=y1 + g, x1=x1 + g + t, y1=y1 + g + t, height=2.5, color=grey),
        Wall(x0=x0 - g - t, y0=y0 - g, x1=x0 - g, y1=y1 + g, height=2.5, color=grey),
        Wall(x0=x1 + g, y0=y0 - g, x1=x1 + g + t, y1=y1 + g, height=2.5, color=grey),
    ]
    return House(
        seed=7,
        split="val",
        rooms=(room,),
        walls=tuple(room_walls(room, [], 2.5)) + tuple(closet),
        objects=(bed,),
    )
