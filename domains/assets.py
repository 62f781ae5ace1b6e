"""Procedural assets: every category as composite primitives with its shape, size and colour range.

An asset faces +x in its own frame (a sofa's seat, a bed's foot, a screen's face), its origin is
on the floor (or on the support it stands on) under its centre. A `Palette` lets a domain give
the same categories its own look while keeping their shapes, so the visual gap between domains
is in appearance, not in what a category is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from domains.spec import RGB, Part

# Top height of each support, so small objects can be placed on them.
SUPPORT_HEIGHT: dict[str, float] = {
    "Table": 0.76,
    "Counter": 0.9,
    "Nightstand": 0.55,
    "Dresser": 0.9,
    "TVStand": 0.5,
    "SinkCabinet": 0.85,
}


@dataclass(frozen=True)
class Palette:
    """How a domain tints categories: a hue-free gain and a bias applied to every base colour."""

    gain: float = 1.0
    bias: RGB = (0.0, 0.0, 0.0)
    jitter: float = 0.06

    def color(self, rng: np.random.Generator, base: RGB) -> RGB:
        c = np.asarray(base) * self.gain + np.asarray(self.bias) + rng.uniform(-self.jitter, self.jitter, 3)
        return tuple(float(v) for v in np.clip(c, 0.02, 0.98))  # type: ignore[return-value]  # three floats: mypy cannot count a generator's items


def _pick(rng: np.random.Generator, options: list[RGB]) -> RGB:
    return options[int(rng.integers(len(options)))]


def box(size: tuple[float, float, float], offset: tuple[float, float, float], color: RGB) -> Part:
    return Part(shape="box", size=size, offset=offset, color=color)


def cyl(d: float, h: float, offset: tuple[float, float, float], color: RGB, axis: str = "z") -> Part:
    size = (h, d, d) if axis == "x" else (d, h, d) if axis == "y" else (d, d, h)
    return Part(shape="cylinder", size=size, offset=offset, color=color, axis=axis)


def sphere(d: float, offset: tuple[float, float, float], color: RGB) -> Part:
    return Part(shape="sphere", size=(d, d, d), offset=offset, color=color)


Builder = Callable[[np.random.Generator, Palette], list[Part]]
WOOD: list[RGB] = [(0.55, 0.37, 0.2), (0.72, 0.55, 0.35), (0.35, 0.22, 0.12), (0.85, 0.75, 0.6)]
FABRIC: list[RGB] = [
    (0.3, 0.35, 0.55),
    (0.55, 0.2, 0.2),
    (0.4, 0.5, 0.35),
    (0.6, 0.58, 0.52),
    (0.25, 0.25, 0.28),
]
CERAMIC: list[RGB] = [(0.9, 0.9, 0.88), (0.25, 0.4, 0.7), (0.2, 0.55, 0.45), (0.75, 0.3, 0.25)]


def alarm_clock(rng: np.random.Generator, pal: Palette) -> list[Part]:
    body = pal.color(rng, _pick(rng, [(0.8, 0.1, 0.1), (0.15, 0.25, 0.7), (0.1, 0.1, 0.1)]))
    s = rng.uniform(0.9, 1.2)
    return [
        box((0.07 * s, 0.13 * s, 0.11 * s), (0, 0, 0.055 * s), body),
        box((0.006, 0.1 * s, 0.08 * s), (0.037 * s, 0, 0.058 * s), pal.color(rng, (0.95, 0.95, 0.9))),
        sphere(0.045 * s, (0, 0.045 * s, 0.125 * s), pal.color(rng, (0.8, 0.75, 0.3))),
        sphere(0.045 * s, (0, -0.045 * s, 0.125 * s), pal.color(rng, (0.8, 0.75, 0.3))),
    ]


def apple(rng: np.random.Generator, pal: Palette) -> list[Part]:
    d = rng.uniform(0.075, 0.1)
    skin = pal.color(rng, _pick(rng, [(0.8, 0.08, 0.08), (0.45, 0.75, 0.2), (0.85, 0.55, 0.1)]))
    return [sphere(d, (0, 0, d / 2), skin), cyl(0.01, 0.03, (0, 0, d + 0.01), (0.35, 0.2, 0.1))]


def baseball_bat(rng: np.random.Generator, pal: Palette) -> list[Part]:
    c = pal.color(rng, _pick(rng, [(0.8, 0.65, 0.4), (0.7, 0.7, 0.72), (0.15, 0.15, 0.15)]))
    grip = pal.color(rng, (0.1, 0.1, 0.1))
    return [
        cyl(0.07, 0.5, (0.15, 0, 0.035), c, axis="x"),
        cyl(0.035, 0.36, (-0.28, 0, 0.035), grip, axis="x"),
    ]


def basketball(rng: np.random.Generator, pal: Palette) -> list[Part]:
    d = rng.uniform(0.22, 0.25)
    return [sphere(d, (0, 0, d / 2), pal.color(rng, (0.88, 0.42, 0.1)))]


def bed(rng: np.random.Generator, pal: Palette) -> list[Part]:
    length, width = rng.uniform(1.9, 2.1), rng.uniform(1.2, 1.8)
    frame, sheet = (
        pal.color(rng, _pick(rng, WOOD)),
        pal.color(rng, _pick(rng, [(0.92, 0.92, 0.9), (0.6, 0.7, 0.85), (0.85, 0.7, 0.7)])),
    )
    return [
        box((length, width, 0.3), (0, 0, 0.15), frame),
        box((length - 0.08, width - 0.06, 0.2), (0.02, 0, 0.4), sheet),
        box((0.08, width, 1.0), (-length / 2 + 0.04, 0, 0.5), frame),
        box((0.35, width * 0.8, 0.1), (-length / 2 + 0.3, 0, 0.55), pal.color(rng, (0.97, 0.97, 0.97))),
    ]


def bowl(rng: np.random.Generator, pal: Palette) -> list[Part]:
    d = rng.uniform(0.15, 0.22)
    c = pal.color(rng, _pick(rng, CERAMIC))
    return [cyl(d * 0.5, 0.02, (0, 0, 0.01), c), cyl(d, 0.06, (0, 0, 0.05), c)]


def chair(rng: np.random.Generator, pal: Palette) -> list[Part]:
    w, c = rng.uniform(0.42, 0.5), pal.color(rng, _pick(rng, WOOD))
    legs = [
        cyl(0.04, 0.44, (sx * (w / 2 - 0.03), sy * (w / 2 - 0.03), 0.22), c)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return [
        box((w, w, 0.05), (0, 0, 0.465), pal.color(rng, _pick(rng, FABRIC + WOOD))),
        box((0.05, w, 0.45), (-w / 2 + 0.025, 0, 0.715), c),
        *legs,
    ]


def garbage_can(rng: np.random.Generator, pal: Palette) -> list[Part]:
    d, h = rng.uniform(0.26, 0.34), rng.uniform(0.35, 0.5)
    c = pal.color(rng, _pick(rng, [(0.5, 0.5, 0.52), (0.2, 0.45, 0.25), (0.2, 0.3, 0.6)]))
    return [
        cyl(d, h, (0, 0, h / 2), c),
        cyl(d + 0.03, 0.03, (0, 0, h + 0.015), pal.color(rng, (0.15, 0.15, 0.15))),
    ]


def house_plant(rng: np.random.Generator, pal: Palette) -> list[Part]:
    pot_h, leaf = rng.uniform(0.2, 0.3), rng.uniform(0.35, 0.55)
    green = pal.color(rng, _pick(rng, [(0.15, 0.5, 0.15), (0.25, 0.6, 0.2), (0.1, 0.4, 0.2)]))
    return [
        cyl(0.25, pot_h, (0, 0, pot_h / 2), pal.color(rng, (0.7, 0.35, 0.2))),
        sphere(leaf, (0, 0, pot_h + leaf * 0.4), green),
        sphere(leaf * 0.7, (0.05, 0.05, pot_h + leaf * 0.85), green),
    ]


def laptop(rng: np.random.Generator, pal: Palette) -> list[Part]:
    c = pal.color(rng, _pick(rng, [(0.75, 0.75, 0.78), (0.12, 0.12, 0.12), (0.3, 0.3, 0.35)]))
    return [
        box((0.24, 0.34, 0.02), (0.02, 0, 0.01), c),
        box((0.02, 0.34, 0.23), (-0.11, 0, 0.135), c),
        box((0.004, 0.3, 0.19), (-0.098, 0, 0.135), pal.color(rng, (0.1, 0.2, 0.45))),
    ]


def mug(rng: np.random.Generator, pal: Palette) -> list[Part]:
    c = pal.color(rng, _pick(rng, CERAMIC + [(0.9, 0.75, 0.2)]))
    return [cyl(0.085, 0.1, (0, 0, 0.05), c), box((0.02, 0.03, 0.065), (0, 0.055, 0.05), c)]


def sofa(rng: np.random.Generator, pal: Palette) -> list[Part]:
    length, c = rng.uniform(1.7, 2.4), pal.color(rng, _pick(rng, FABRIC))
    return [
        box((0.9, length, 0.42), (0, 0, 0.21), c),
        box((0.22, length, 0.48), (-0.34, 0, 0.66), c),
        box((0.9, 0.2, 0.26), (0, length / 2 - 0.1, 0.55), c),
        box((0.9, 0.2, 0.26), (0, -length / 2 + 0.1, 0.55), c),
        box((0.6, length - 0.44, 0.1), (0.08, 0, 0.47), pal.color(rng, _pick(rng, FABRIC))),
    ]


def spray_bottle(rng: np.random.Generator, pal: Palette) -> list[Part]:
    c = pal.color(rng, _pick(rng, [(0.2, 0.5, 0.9), (0.3, 0.8, 0.4), (0.95, 0.95, 0.95), (0.9, 0.3, 0.6)]))
    return [
        cyl(0.07, 0.17, (0, 0, 0.085), c),
        cyl(0.03, 0.04, (0, 0, 0.19), pal.color(rng, (0.9, 0.9, 0.9))),
        box((0.07, 0.03, 0.04), (0.02, 0, 0.225), pal.color(rng, (0.1, 0.1, 0.1))),
    ]


def television(rng: np.random.Generator, pal: Palette) -> list[Part]:
    w, h = rng.uniform(0.9, 1.3), rng.uniform(0.55, 0.75)
    return [
        box((0.25, 0.35, 0.03), (0, 0, 0.015), pal.color(rng, (0.1, 0.1, 0.1))),
        box((0.05, 0.06, 0.12), (-0.02, 0, 0.09), pal.color(rng, (0.1, 0.1, 0.1))),
        box((0.06, w, h), (-0.02, 0, 0.15 + h / 2), pal.color(rng, (0.06, 0.06, 0.07))),
        box((0.004, w - 0.06, h - 0.06), (0.012, 0, 0.15 + h / 2), pal.color(rng, (0.12, 0.2, 0.35))),
    ]


def toilet(rng: np.random.Generator, pal: Palette) -> list[Part]:
    white = pal.color(rng, _pick(rng, [(0.95, 0.95, 0.95), (0.9, 0.9, 0.85)]))
    return [
        cyl(0.36, 0.4, (0.1, 0, 0.2), white),
        cyl(0.4, 0.04, (0.1, 0, 0.42), white),
        box((0.2, 0.44, 0.42), (-0.17, 0, 0.55), white),
    ]


def vase(rng: np.random.Generator, pal: Palette) -> list[Part]:
    c = pal.color(rng, _pick(rng, CERAMIC + [(0.6, 0.2, 0.55)]))
    h = rng.uniform(0.2, 0.32)
    return [sphere(0.15, (0, 0, 0.075), c), cyl(0.08, h - 0.08, (0, 0, 0.08 + (h - 0.08) / 2), c)]


# -- furniture (supports and obstacles, never goals) and distractors ---------------------------


def table(rng: np.random.Generator, pal: Palette) -> list[Part]:
    lx, ly, c = rng.uniform(0.8, 1.4), rng.uniform(0.7, 0.9), pal.color(rng, _pick(rng, WOOD))
    top = SUPPORT_HEIGHT["Table"]
    legs = [
        cyl(0.05, top - 0.04, (sx * (lx / 2 - 0.05), sy * (ly / 2 - 0.05), (top - 0.04) / 2), c)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return [box((lx, ly, 0.04), (0, 0, top - 0.02), c), *legs]


def _cabinet(name: str, depth: float, width: float, base: list[RGB]) -> Builder:
    def build(rng: np.random.Generator, pal: Palette) -> list[Part]:
        h, c = SUPPORT_HEIGHT[name], pal.color(rng, _pick(rng, base))
        return [
            box((depth, width, h - 0.03), (0, 0, (h - 0.03) / 2), c),
            box((depth + 0.02, width + 0.02, 0.03), (0.01, 0, h - 0.015), pal.color(rng, (0.85, 0.85, 0.82))),
            box((0.01, width * 0.9, 0.02), (depth / 2 + 0.005, 0, h - 0.12), pal.color(rng, (0.2, 0.2, 0.2))),
        ]

    return build


def fridge(rng: np.random.Generator, pal: Palette) -> list[Part]:
    c = pal.color(rng, _pick(rng, [(0.9, 0.9, 0.92), (0.7, 0.72, 0.75)]))
    return [box((0.7, 0.75, 1.8), (0, 0, 0.9), c), box((0.02, 0.05, 0.5), (0.36, 0.3, 1.2), (0.2, 0.2, 0.2))]


def floor_lamp(rng: np.random.Generator, pal: Palette) -> list[Part]:
    return [
        cyl(0.28, 0.03, (0, 0, 0.015), pal.color(rng, (0.15, 0.15, 0.15))),
        cyl(0.03, 1.4, (0, 0, 0.72), pal.color(rng, (0.6, 0.6, 0.6))),
        cyl(0.4, 0.3, (0, 0, 1.5), pal.color(rng, (0.95, 0.9, 0.75))),
    ]


def cardboard_box(rng: np.random.Generator, pal: Palette) -> list[Part]:
    s = rng.uniform(0.3, 0.5)
    return [box((s, s * 1.2, s * 0.8), (0, 0, s * 0.4), pal.color(rng, (0.7, 0.55, 0.35)))]


def book(rng: np.random.Generator, pal: Palette) -> list[Part]:
    return [
        box(
            (0.16, 0.23, 0.04),
            (0, 0, 0.02),
            pal.color(rng, _pick(rng, [(0.6, 0.1, 0.1), (0.1, 0.3, 0.6), (0.2, 0.5, 0.2)])),
        )
    ]


def shelf(rng: np.random.Generator, pal: Palette) -> list[Part]:
    c = pal.color(rng, _pick(rng, WOOD))
    return [box((0.35, 0.9, 0.03), (0, 0, z), c) for z in (0.02, 0.5, 1.0, 1.5)] + [
        box((0.35, 0.03, 1.55), (0, y, 0.775), c) for y in (-0.435, 0.435)
    ]


BUILDERS: dict[str, Builder] = {
    "AlarmClock": alarm_clock,
    "Apple": apple,
    "BaseballBat": baseball_bat,
    "BasketBall": basketball,
    "Bed": bed,
    "Bowl": bowl,
    "Chair": chair,
    "GarbageCan": garbage_can,
    "HousePlant": house_plant,
    "Laptop": laptop,
    "Mug": mug,
    "Sofa": sofa,
    "SprayBottle": spray_bottle,
    "Television": television,
    "Toilet": toilet,
    "Vase": vase,
    "Table": table,
    "Counter": _cabinet("Counter", 0.6, 1.8, WOOD + [(0.9, 0.9, 0.9)]),
    "Nightstand": _cabinet("Nightstand", 0.4, 0.45, WOOD),
    "Dresser": _cabinet("Dresser", 0.5, 1.0, WOOD),
    "TVStand": _cabinet("TVStand", 0.45, 1.4, WOOD + [(0.15, 0.15, 0.15)]),
    "SinkCabinet": _cabinet("SinkCabinet", 0.5, 0.8, [(0.95, 0.95, 0.95), (0.6, 0.65, 0.7)]),
    "Fridge": fridge,
    "FloorLamp": floor_lamp,
    "Box": cardboard_box,
    "Book": book,
    "Shelf": shelf,
}


def build_parts(category: str, rng: np.random.Generator, palette: Palette) -> tuple[Part, ...]:
    """The parts of one instance of `category`, drawn from its size and colour ranges."""
    return tuple(BUILDERS[category](rng, palette))
