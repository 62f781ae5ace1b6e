"""The house spec language and the PyBullet house generator."""

from __future__ import annotations

import numpy as np
import pytest

from domains.geometry import Motion, geodesic_field
from domains.navscene import build_navscene
from domains.pybullet_houses.generator import SPLITS, generate_house
from domains.spec import GOAL_CATEGORIES, House, SpecError


def test_same_seed_same_house_and_json_round_trip() -> None:
    a, b = generate_house(100_007, "val"), generate_house(100_007, "val")
    assert a == b
    assert a.to_json() == b.to_json()
    assert House.from_json(a.to_json()) == a
    assert generate_house(100_008, "val") != a


def test_splits_are_disjoint_seed_ranges() -> None:
    ranges = sorted(SPLITS.values())
    for (_, hi), (lo, _) in zip(ranges, ranges[1:]):
        assert hi <= lo


def test_houses_have_one_to_six_rooms_and_all_goal_categories_occur() -> None:
    houses = [generate_house(s, "train") for s in range(120)]
    rooms = {len(h.rooms) for h in houses}
    assert rooms == set(range(1, 7))
    seen = {c for h in houses for c in h.goal_categories_present()}
    assert seen == set(GOAL_CATEGORIES)
    with_distractors = [any(o.role == "distractor" for o in h.objects) for h in houses]
    assert np.mean(with_distractors) > 0.8


def test_every_room_is_reachable_from_every_other() -> None:
    """Doorways connect the rooms: the geodesic field from one room reaches the free part of each."""
    for seed in range(100_000, 100_015):
        house = generate_house(seed, "val")
        scene = build_navscene(house, Motion(), 0.87)
        cx, cy = scene.grid.centers()
        in_room = [
            (cx > r.x0) & (cx < r.x1) & (cy > r.y0) & (cy < r.y1) & scene.grid.free for r in house.rooms
        ]
        field = geodesic_field(scene.grid, scene.graph, in_room[0])
        for mask in in_room[1:]:
            assert np.isfinite(field[mask]).any(), f"house {seed}: a room is cut off"


_GOOD = generate_house(100_001, "val").model_dump(mode="json")


def _mutate(fn) -> str:
    import copy
    import json

    data = copy.deepcopy(_GOOD)
    fn(data)
    return json.dumps(data)


def _set(path: list, value: object):
    def apply(d: dict) -> None:
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value

    return apply


_first_goal = next(i for i, o in enumerate(_GOOD["objects"]) if o["role"] == "goal")


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("{not json", "malformed house JSON"),
        ('{"seed": 1}', "malformed house JSON at split"),
        (_mutate(_set(["rooms"], [])), "at rooms: Tuple should have at least 1 item"),
        (
            _mutate(_set(["objects", _first_goal, "category"], "Unicorn")),
            f"at objects.{_first_goal}: unknown goal category 'Unicorn'; allowed: AlarmClock",
        ),
        (_mutate(_set(["objects", 0, "parts"], [])), "at objects.0.parts"),
        (_mutate(_set(["rooms", 0, "x1"], -5.0)), "at rooms.0: needs x0 < x1 and y0 < y1"),
        (
            _mutate(_set(["walls", 0, "color"], [5, -1, 0])),
            "at walls.0.color.0: Input should be less than or equal to 1",
        ),
    ],
)
def test_malformed_json_is_one_line_error(text: str, fragment: str) -> None:
    with pytest.raises(SpecError) as e:
        House.from_json(text)
    assert fragment in str(e.value)
    assert "\n" not in str(e.value)
