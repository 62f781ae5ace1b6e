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
        in_room = [(cx > r.x0) & (cx < r.x1) & (cy > r.y0) & (cy < r.y1) & scene.grid.free for r in house.rooms]
        field = geodesic_field(scene.grid, scene.graph, in_room[0])
        for mask in in_room[1:]:
            assert np.isfinite(field[mask]).any(), f"house {seed}: a room is cut off"


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("{not json", "malformed house JSON"),
        ('{"seed": 1}', "malformed house JSON at split"),
        ('{"seed": 1, "split": "val", "rooms": [], "walls": [], "objects": [{"id": 0}]}', "objects.0"),
    ],
)
def test_malformed_json_is_one_line_error(text: str, fragment: str) -> None:
    with pytest.raises(SpecError) as e:
        House.from_json(text)
    assert fragment in str(e.value)
    assert "\n" not in str(e.value)
