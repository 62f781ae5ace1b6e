"""The house spec language: a house as pure data, shared by every simulator.

A house is rooms (floor rectangles), walls (boxes already cut for doorways) and objects
(composite primitives). Nothing here knows a simulator: each domain's `sim.py` builds its
own look from these numbers, and collisions, geodesics and the expert read the same numbers,
so what is rendered and what blocks the agent agree by construction.

Conventions: metres, z up, yaw in degrees counter-clockwise from +x. Objects turn only by
multiples of 90 degrees so that every footprint is an axis-aligned rectangle.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

# The 16 ProcTHOR ObjectNav goal categories used by the paper, in its (alphabetical) order.
GOAL_CATEGORIES: tuple[str, ...] = (
    "AlarmClock",
    "Apple",
    "BaseballBat",
    "BasketBall",
    "Bed",
    "Bowl",
    "Chair",
    "GarbageCan",
    "HousePlant",
    "Laptop",
    "Mug",
    "Sofa",
    "SprayBottle",
    "Television",
    "Toilet",
    "Vase",
)

Unit = Annotated[float, Field(ge=0.0, le=1.0)]
RGB = tuple[Unit, Unit, Unit]
Vec3 = tuple[float, float, float]


class SpecError(ValueError):
    """A house spec that cannot be read: the message says what is wrong."""


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Part(_Frozen):
    """One primitive of an object, in the object's frame (before its yaw)."""

    shape: Literal["box", "cylinder", "sphere"]
    size: Vec3 = Field(description="box: full extents; cylinder: (2r, 2r, height); sphere: (2r, 2r, 2r)")
    offset: Vec3 = Field(description="centre of the part relative to the object's floor origin")
    color: RGB
    axis: Literal["x", "y", "z"] = Field("z", description="a cylinder's axis")

    @field_validator("size")
    @classmethod
    def _positive(cls, v: Vec3) -> Vec3:
        if min(v) <= 0:
            raise ValueError(f"part size must be positive, got {v}")
        return v


class ObjectSpec(_Frozen):
    """A placed object: a goal instance, furniture or a distractor."""

    id: int
    category: str
    role: Literal["goal", "furniture", "distractor"]
    position: Vec3 = Field(description="floor origin of the object (z is the height it stands on)")
    yaw: Literal[0, 90, 180, 270] = 0
    parts: tuple[Part, ...] = Field(min_length=1)
    blocks: bool = Field(True, description="whether the agent collides with its footprint")

    @model_validator(mode="after")
    def _goal_is_a_goal_category(self) -> ObjectSpec:
        if self.role == "goal" and self.category not in GOAL_CATEGORIES:
            raise ValueError(
                f"unknown goal category {self.category!r}; allowed: {', '.join(GOAL_CATEGORIES)}"
            )
        return self


class _Rect(_Frozen):
    x0: float
    y0: float
    x1: float
    y1: float

    @model_validator(mode="after")
    def _ordered(self) -> _Rect:
        if not (self.x0 < self.x1 and self.y0 < self.y1):
            raise ValueError(f"needs x0 < x1 and y0 < y1, got ({self.x0}, {self.y0}, {self.x1}, {self.y1})")
        return self


class Wall(_Rect):
    """An axis-aligned wall box (x0<x1, y0<y1), floor to height."""

    height: float = Field(gt=0)
    color: RGB


class Room(_Rect):
    id: int
    kind: Literal["LivingRoom", "Kitchen", "Bedroom", "Bathroom"]
    floor_color: RGB
    wall_color: RGB


class House(_Frozen):
    """A whole house: what a generator emits and a simulator builds."""

    seed: int
    split: Literal["train", "val", "test"]
    rooms: tuple[Room, ...] = Field(min_length=1)
    walls: tuple[Wall, ...]
    objects: tuple[ObjectSpec, ...]
    wall_height: float = 2.5

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        xs = [r.x0 for r in self.rooms] + [r.x1 for r in self.rooms]
        ys = [r.y0 for r in self.rooms] + [r.y1 for r in self.rooms]
        return min(xs), min(ys), max(xs), max(ys)

    def goal_categories_present(self) -> list[str]:
        present = {o.category for o in self.objects if o.role == "goal"}
        return [c for c in GOAL_CATEGORIES if c in present]

    def to_json(self) -> str:
        return self.model_dump_json(indent=1)

    @classmethod
    def from_json(cls, text: str) -> House:
        """Parse a house; malformed input raises SpecError with a one-line reason."""
        try:
            return cls.model_validate_json(text)
        except ValidationError as e:
            first = e.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "<root>"
            msg = first["msg"].removeprefix("Value error, ").replace("\n", " ")
            raise SpecError(f"malformed house JSON at {where}: {msg}") from None
        except json.JSONDecodeError as e:  # pragma: no cover - pydantic wraps these
            raise SpecError(f"malformed house JSON: {e}") from None


def part_world_aabb(obj: ObjectSpec, part: Part) -> tuple[Vec3, Vec3]:
    """World-frame axis-aligned box of one part (exact, since yaw is a multiple of 90)."""
    sx, sy, sz = part.size
    ox, oy, oz = part.offset
    if obj.yaw in (90, 270):
        sx, sy = sy, sx
    c, s = {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}[obj.yaw]
    wx, wy = c * ox - s * oy, s * ox + c * oy
    px, py, pz = obj.position
    lo = (px + wx - sx / 2, py + wy - sy / 2, pz + oz - sz / 2)
    hi = (px + wx + sx / 2, py + wy + sy / 2, pz + oz + sz / 2)
    return lo, hi


def object_aabb(obj: ObjectSpec) -> tuple[Vec3, Vec3]:
    """World-frame axis-aligned bounding box of a whole object."""
    boxes = [part_world_aabb(obj, p) for p in obj.parts]
    lo = tuple(min(b[0][i] for b in boxes) for i in range(3))
    hi = tuple(max(b[1][i] for b in boxes) for i in range(3))
    return lo, hi  # type: ignore[return-value]  # two Vec3: mypy cannot count a generator's items
