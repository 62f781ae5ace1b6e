"""Pictures: the top-down map and frame sheets are valid PNGs of the promised sizes, written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from domains.pybullet_houses.generator import generate_house
from transfer.report.pictures import (
    STRIP_LABEL_H,
    STRIP_PAD,
    atomic_write_bytes,
    draw_topdown,
    frame_strip,
    save_frames,
)


@pytest.fixture(scope="module")
def house():
    return generate_house(100_003, "val")


def _trajectory(house) -> list[tuple[float, float, float]]:
    r = house.rooms[0]
    cx, cy = (r.x0 + r.x1) / 2, (r.y0 + r.y1) / 2
    return [
        (cx, cy, 0.0),
        (cx + 0.25, cy, 0.0),
        (cx + 0.25, cy, 90.0),
        (cx + 0.25, cy + 0.25, 90.0),
        (cx + 0.25, cy + 0.5, 120.0),
    ]


def _assert_only(directory: Path, names: set[str]) -> None:
    assert {p.name for p in directory.iterdir()} == names  # no temp files left behind


@pytest.mark.parametrize("success", [True, False, None])
def test_draw_topdown_writes_valid_png(tmp_path: Path, house, success: bool | None) -> None:
    goal = house.goal_categories_present()[0]
    free = np.ones((40, 60), bool)
    free[10:20, 10:30] = False
    out = draw_topdown(
        house, _trajectory(house), tmp_path / "map.png", goal_category=goal, success=success, free=free
    )
    assert out == tmp_path / "map.png"
    assert out.stat().st_size > 0
    with Image.open(out) as img:
        assert img.format == "PNG"
        assert img.width > 200 and img.height > 200
        arr = np.asarray(img.convert("RGB"))
    assert len(np.unique(arr.reshape(-1, 3), axis=0)) > 10  # not a single colour
    _assert_only(tmp_path, {"map.png"})


def test_draw_topdown_minimal_inputs(tmp_path: Path, house) -> None:
    # No goal, no grid, a single-pose trajectory, and an empty one: both still draw.
    draw_topdown(house, _trajectory(house)[:1], tmp_path / "one.png")
    draw_topdown(house, [], tmp_path / "none.png", title="empty")
    for name in ("one.png", "none.png"):
        with Image.open(tmp_path / name) as img:
            arr = np.asarray(img.convert("RGB"))
        # the house is drawn either way
        assert arr.shape[0] > 200 and len(np.unique(arr.reshape(-1, 3), axis=0)) > 10, name
    one, none = (np.asarray(Image.open(tmp_path / n).convert("RGB")) for n in ("one.png", "none.png"))
    assert one.shape != none.shape or (one != none).any()  # the single pose (and the title) show
    _assert_only(tmp_path, {"one.png", "none.png"})


def _frames(n: int, h: int = 32, w: int = 32) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_save_frames(tmp_path: Path) -> None:
    frames = _frames(5)
    paths = save_frames(frames, tmp_path / "frames", prefix="ep")
    assert [p.name for p in paths] == [f"ep_{i:04d}.png" for i in range(5)]
    _assert_only(tmp_path / "frames", {p.name for p in paths})
    for p, f in zip(paths, frames):
        with Image.open(p) as img:
            assert np.array_equal(np.asarray(img), f)  # PNG is lossless


def test_frame_strip_size_without_labels(tmp_path: Path) -> None:
    out = frame_strip(_frames(5), tmp_path / "strip.png", columns=4, scale=2)
    with Image.open(out) as img:
        # 4 columns x 64 px + 5 pads of 2 px; 2 rows x 64 px + 3 pads.
        assert img.size == (4 * 64 + 5 * STRIP_PAD, 2 * 64 + 3 * STRIP_PAD) == (266, 134)
        arr = np.asarray(img.convert("RGB"))
    tile = _frames(5)[0].repeat(2, axis=0).repeat(2, axis=1)
    # nearest-neighbour upscale
    assert np.array_equal(arr[STRIP_PAD : STRIP_PAD + 64, STRIP_PAD : STRIP_PAD + 64], tile)
    _assert_only(tmp_path, {"strip.png"})


def test_frame_strip_size_with_labels(tmp_path: Path) -> None:
    labels = ["MoveAhead", "RotateLeft", "RotateRight", "LookDown", "Done"]
    out = frame_strip(_frames(5), tmp_path / "strip.png", columns=4, scale=2, labels=labels)
    with Image.open(out) as img:
        assert img.size == (266, 2 * (64 + STRIP_LABEL_H) + 3 * STRIP_PAD) == (266, 158)
        band = np.asarray(img.convert("L"))[
            STRIP_PAD + 64 : STRIP_PAD + 64 + STRIP_LABEL_H, STRIP_PAD : STRIP_PAD + 64
        ]
    assert band.min() < 128  # some label ink under the first tile
    # Fewer frames than columns: the sheet is only as wide as the frames.
    with Image.open(frame_strip(_frames(3), tmp_path / "short.png", columns=8, scale=1)) as img:
        assert img.size == (3 * 32 + 4 * STRIP_PAD, 32 + 2 * STRIP_PAD)
    with pytest.raises(ValueError):
        frame_strip(_frames(2), tmp_path / "bad.png", labels=["one"])


def test_atomic_write_bytes_replaces(tmp_path: Path) -> None:
    p = tmp_path / "sub" / "x.bin"
    atomic_write_bytes(p, b"one")
    atomic_write_bytes(p, b"two")
    assert p.read_bytes() == b"two"
    _assert_only(p.parent, {"x.bin"})
