"""Layout helpers shared by house generators: walls cut for doorways, and furniture placement
that keeps footprints apart and doorways clear. Pure functions of a numpy Generator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from domains.assets import SUPPORT_HEIGHT, Palette, build_parts
from domains.spec import RGB, House, ObjectSpec, Part, Room, Wall, object_aabb

WALL_THICKNESS = 0.06  # each room owns the inner half of a shared wall
DOOR_WIDTH = 1.0


@dataclass(frozen=True)
class Door:
    """A doorway on the line x=`at` (axis 'x') or y=`at` (axis 'y'), centred at `center`."""

    axis: str
    at: float
    center: float
    width: float = DOOR_WIDTH


def shared_edge(a: Room, b: Room, min_overlap: float) -> tuple[str, float, float, float] | None:
    """(axis, line, lo, hi) of the wall two rooms share, if it is at least `min_overlap` long.

    axis 'x' is a wall on the line x=line spanning y in [lo, hi]; axis 'y' the other way.
    """
    eps = 1e-6
    if abs(a.x1 - b.x0) < eps or abs(a.x0 - b.x1) < eps:
        axis, line, lo, hi = "x", (a.x1 if abs(a.x1 - b.x0) < eps else a.x0), max(a.y0, b.y0), min(a.y1, b.y1)
    elif abs(a.y1 - b.y0) < eps or abs(a.y0 - b.y1) < eps:
        axis, line, lo, hi = "y", (a.y1 if abs(a.y1 - b.y0) < eps else a.y0), max(a.x0, b.x0), min(a.x1, b.x1)
    else:
        return None
    return (axis, line, lo, hi) if hi - lo >= min_overlap else None


def connect_rooms(
    rooms: list[Room],
    rng: np.random.Generator,
    extra_door_p: float = 0.3,
    width: tuple[float, float] = (DOOR_WIDTH, DOOR_WIDTH),
) -> list[Door]:
    """Doors along a random spanning tree of the rooms' adjacency, plus some extra loops.

    `width` is the range door widths are drawn from; an edge too short for the door is skipped.
    """
    edges = []
    for i in range(len(rooms)):
        for j in range(i + 1, len(rooms)):
            e = shared_edge(rooms[i], rooms[j], width[0] + 0.6)
            if e:
                edges.append((i, j, e))
    order = rng.permutation(len(edges))
    parent = list(range(len(rooms)))

    def root(k: int) -> int:
        while parent[k] != k:
            k = parent[k]
        return k

    doors = []
    for k in order:
        i, j, (axis, line, lo, hi) = edges[k]
        joined = root(i) != root(j)
        if joined or rng.random() < extra_door_p:
            parent[root(i)] = root(j)
            # A fixed width draws nothing, so houses made before widths could vary stay the same.
            w = width[0] if width[0] == width[1] else float(min(rng.uniform(*width), hi - lo - 0.6))
            center = rng.uniform(lo + 0.3 + w / 2, hi - 0.3 - w / 2)
            doors.append(Door(axis, line, float(center), w))
    return doors


def _cut(lo: float, hi: float, gaps: list[tuple[float, float]]) -> list[tuple[float, float]]:
    pieces, start = [], lo
    for g0, g1 in sorted(gaps):
        if g1 <= start or g0 >= hi:
            continue
        if g0 > start:
            pieces.append((start, g0))
        start = max(start, g1)
    if start < hi:
        pieces.append((start, hi))
    return [p for p in pieces if p[1] - p[0] > 1e-3]


def room_walls(room: Room, doors: list[Door], height: float, t: float = WALL_THICKNESS) -> list[Wall]:
    """The four inner wall halves of a room, cut where a door lies on their line."""
    walls = []
    sides = (
        ("x", room.x0, room.y0, room.y1, +1),
        ("x", room.x1, room.y0, room.y1, -1),
        ("y", room.y0, room.x0, room.x1, +1),
        ("y", room.y1, room.x0, room.x1, -1),
    )
    for axis, line, lo, hi, inward in sides:
        gaps = [
            (d.center - d.width / 2, d.center + d.width / 2)
            for d in doors
            if d.axis == axis and abs(d.at - line) < 1e-6
        ]
        for a, b in _cut(lo, hi, gaps):
            inner = line + inward * t
            w0, w1 = min(line, inner), max(line, inner)
            if axis == "x":
                walls.append(Wall(x0=w0, y0=a, x1=w1, y1=b, height=height, color=room.wall_color))
            else:
                walls.append(Wall(x0=a, y0=w0, x1=b, y1=w1, height=height, color=room.wall_color))
    return walls


def door_keepouts(doors: list[Door], depth: float = 0.9) -> list[tuple[float, float, float, float]]:
    """Rectangles either side of each doorway that furniture must leave free."""
    out = []
    for d in doors:
        a, b = d.center - d.width / 2 - 0.1, d.center + d.width / 2 + 0.1
        out.append(
            (d.at - depth, a, d.at + depth, b) if d.axis == "x" else (a, d.at - depth, b, d.at + depth)
        )
    return out


def _footprint(
    parts: tuple[Part, ...], yaw: int, x: float, y: float, z: float
) -> tuple[float, float, float, float, float]:
    probe = ObjectSpec(id=0, category="probe", role="furniture", position=(x, y, z), yaw=yaw, parts=parts)
    lo, hi = object_aabb(probe)
    return lo[0], lo[1], hi[0], hi[1], hi[2]


def _overlaps(r: tuple[float, ...], others: Sequence[tuple[float, ...]], gap: float) -> bool:
    return any(
        r[0] < o[2] + gap and o[0] < r[2] + gap and r[1] < o[3] + gap and o[1] < r[3] + gap for o in others
    )


@dataclass
class Placer:
    """Places objects in one house, keeping floor footprints `gap` apart and doorways clear."""

    rng: np.random.Generator
    palette: Palette
    keepouts: list[tuple[float, float, float, float]]
    gap: float = 0.45
    objects: list[ObjectSpec] = field(default_factory=list)
    _floor: list[tuple[float, ...]] = field(default_factory=list)

    def _add(
        self,
        category: str,
        role: str,
        parts: tuple[Part, ...],
        pos: tuple[float, float, float],
        yaw: int,
        blocks: bool,
    ) -> ObjectSpec:
        obj = ObjectSpec(
            id=len(self.objects),
            category=category,
            role=role,
            position=pos,
            yaw=yaw,
            parts=parts,
            blocks=blocks,
        )
        self.objects.append(obj)
        return obj

    def against_wall(self, room: Room, category: str, role: str, tries: int = 30) -> ObjectSpec | None:
        """Back to a random wall, facing into the room."""
        parts = build_parts(category, self.rng, self.palette)
        back = -min(p.offset[0] - p.size[0] / 2 for p in parts) + 0.02
        t = WALL_THICKNESS
        for _ in range(tries):
            side = int(self.rng.integers(4))
            yaw, (x, y) = {
                0: (0, (room.x0 + t + back, self.rng.uniform(room.y0 + 0.5, room.y1 - 0.5))),
                1: (180, (room.x1 - t - back, self.rng.uniform(room.y0 + 0.5, room.y1 - 0.5))),
                2: (90, (self.rng.uniform(room.x0 + 0.5, room.x1 - 0.5), room.y0 + t + back)),
                3: (270, (self.rng.uniform(room.x0 + 0.5, room.x1 - 0.5), room.y1 - t - back)),
            }[side]
            if (obj := self._try_floor(room, category, role, parts, x, y, yaw)) is not None:
                return obj
        return None

    def free_standing(self, room: Room, category: str, role: str, tries: int = 30) -> ObjectSpec | None:
        parts = build_parts(category, self.rng, self.palette)
        for _ in range(tries):
            x, y = (
                self.rng.uniform(room.x0 + 0.4, room.x1 - 0.4),
                self.rng.uniform(room.y0 + 0.4, room.y1 - 0.4),
            )
            yaw = int(self.rng.choice([0, 90, 180, 270]))
            if (obj := self._try_floor(room, category, role, parts, x, y, yaw)) is not None:
                return obj
        return None

    def _try_floor(
        self, room: Room, category: str, role: str, parts: tuple[Part, ...], x: float, y: float, yaw: int
    ) -> ObjectSpec | None:
        fp = _footprint(parts, yaw, x, y, 0.0)
        t = WALL_THICKNESS
        inside = (
            fp[0] >= room.x0 + t and fp[2] <= room.x1 - t and fp[1] >= room.y0 + t and fp[3] <= room.y1 - t
        )
        if not inside or _overlaps(fp, self._floor, self.gap) or _overlaps(fp, self.keepouts, 0.0):
            return None
        self._floor.append(fp)
        return self._add(category, role, parts, (float(x), float(y), 0.0), yaw, blocks=True)

    def on_support(self, support: ObjectSpec, category: str, role: str) -> ObjectSpec | None:
        """On top of a table, counter or stand, away from the edges, not on another object."""
        parts = build_parts(category, self.rng, self.palette)
        lo, hi = object_aabb(support)
        z = SUPPORT_HEIGHT[support.category]
        taken = [self._xy_box(o) for o in self.objects if abs(o.position[2] - z) < 1e-6 and o.position[2] > 0]
        for _ in range(20):
            yaw = (support.yaw + int(self.rng.choice([0, 0, 90, 270]))) % 360
            x, y = self.rng.uniform(lo[0] + 0.12, hi[0] - 0.12), self.rng.uniform(lo[1] + 0.12, hi[1] - 0.12)
            fp = _footprint(parts, yaw, x, y, z)
            if fp[0] < lo[0] or fp[2] > hi[0] or fp[1] < lo[1] or fp[3] > hi[1] or _overlaps(fp, taken, 0.05):
                continue
            return self._add(category, role, parts, (float(x), float(y), z), yaw, blocks=False)
        return None

    @staticmethod
    def _xy_box(o: ObjectSpec) -> tuple[float, float, float, float]:
        lo, hi = object_aabb(o)
        return lo[0], lo[1], hi[0], hi[1]


def jitter_color(rng: np.random.Generator, base: RGB, amount: float = 0.08) -> RGB:
    return tuple(float(v) for v in np.clip(np.asarray(base) + rng.uniform(-amount, amount, 3), 0.02, 0.98))  # type: ignore[return-value]  # three floats: mypy cannot count a generator's items


def split_rooms(
    rng: np.random.Generator, n: int, area_per_room: tuple[float, float] = (10.0, 18.0)
) -> list[tuple[float, float, float, float]]:
    """A footprint sized for `n` rooms, split by binary space partition along long sides."""
    area = n * rng.uniform(*area_per_room)
    aspect = rng.uniform(0.7, 1.5)
    w = float(np.sqrt(area * aspect))
    h = float(area / w)
    rects = [(0.0, 0.0, round(w, 2), round(h, 2))]
    while len(rects) < n:
        rects.sort(key=lambda r: (r[2] - r[0]) * (r[3] - r[1]))
        x0, y0, x1, y1 = rects.pop()
        f = rng.uniform(0.38, 0.62)
        if x1 - x0 >= y1 - y0:
            xm = round(x0 + f * (x1 - x0), 2)
            rects += [(x0, y0, xm, y1), (xm, y0, x1, y1)]
        else:
            ym = round(y0 + f * (y1 - y0), 2)
            rects += [(x0, y0, x1, ym), (x0, ym, x1, y1)]
    return rects


def room_kinds(rng: np.random.Generator, rects: list[tuple[float, float, float, float]]) -> list[str]:
    """Largest room is the living room, then kitchen, bedroom, bathroom (smallest); others random."""
    order = np.argsort([-(r[2] - r[0]) * (r[3] - r[1]) for r in rects])
    base = ["LivingRoom", "Kitchen", "Bedroom", "Bathroom"]
    kinds = [""] * len(rects)
    if len(rects) >= 4:
        kinds[order[-1]] = "Bathroom"
    for rank, i in enumerate(order):
        if not kinds[i]:
            kinds[i] = (
                base[rank] if rank < 3 else str(rng.choice(["Bedroom", "LivingRoom", "Kitchen", "Bedroom"]))
            )
    return kinds


def furnish(
    placer: Placer,
    room: Room,
    rng: np.random.Generator,
    recipes: dict[str, list[tuple[str, str, str, float]]],
) -> None:
    """Place a room's recipe: each line with its probability, small objects on earlier supports."""
    supports: list[ObjectSpec] = []
    for category, role, how, p in recipes[room.kind]:
        if rng.random() >= p:
            continue
        if how.startswith("on"):
            wanted = how.partition(":")[2]
            options = [s for s in supports if not wanted or s.category == wanted]
            if options:
                placer.on_support(options[int(rng.integers(len(options)))], category, role)
            continue
        place = placer.against_wall if how == "wall" else placer.free_standing
        obj = place(room, category, role)
        if obj is not None and category in (
            "Table",
            "Counter",
            "Nightstand",
            "Dresser",
            "TVStand",
            "SinkCabinet",
        ):
            supports.append(obj)


@dataclass(frozen=True)
class Style:
    """What a generator chooses beyond the room rectangles: colours, doors, spacing, recipes."""

    floors: list[RGB]
    walls: list[RGB]
    wall_height: float
    palette: Palette
    recipes: dict[str, list[tuple[str, str, str, float]]]
    floor_jitter: float = 0.08
    wall_jitter: float = 0.04
    extra_door_p: float = 0.3
    door_width: tuple[float, float] = (DOOR_WIDTH, DOOR_WIDTH)
    gap: float = 0.45


def assemble_house(
    rng: np.random.Generator,
    seed: int,
    split: str,
    rects: list[tuple[float, float, float, float]],
    kinds: list[str],
    style: Style,
) -> House:
    """Rooms coloured, joined by doors, walled and furnished: the part every generator shares."""
    rooms = [
        Room(
            id=i,
            kind=k,
            x0=r[0],
            y0=r[1],
            x1=r[2],
            y1=r[3],
            floor_color=jitter_color(
                rng, style.floors[int(rng.integers(len(style.floors)))], style.floor_jitter
            ),
            wall_color=jitter_color(rng, style.walls[int(rng.integers(len(style.walls)))], style.wall_jitter),
        )
        for i, (r, k) in enumerate(zip(rects, kinds))
    ]
    doors = connect_rooms(rooms, rng, extra_door_p=style.extra_door_p, width=style.door_width)
    walls = [w for room in rooms for w in room_walls(room, doors, style.wall_height)]
    placer = Placer(rng, style.palette, door_keepouts(doors), gap=style.gap)
    for room in rooms:
        furnish(placer, room, rng, style.recipes)
    return House(
        seed=seed,
        split=split,
        rooms=tuple(rooms),
        walls=tuple(walls),
        objects=tuple(placer.objects),
        wall_height=style.wall_height,
    )
