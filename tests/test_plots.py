"""Plots: curves, codebook heatmaps and map grids are real, non-blank PNGs; bad input fails early."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from transfer.report.plots import (
    MODEL_NAMES,
    mean_band,
    model_colour,
    part_style,
    plot_curves,
    plot_topdown_grid,
    plot_usage_heatmap,
)


def _pixels(path: Path) -> np.ndarray:
    with Image.open(path) as img:
        assert img.format == "PNG"
        return np.asarray(img.convert("RGB"))


def _assert_picture(path: Path, min_side: int = 200) -> np.ndarray:
    arr = _pixels(path)
    assert arr.shape[0] > min_side and arr.shape[1] > min_side
    assert len(np.unique(arr.reshape(-1, 3), axis=0)) > 10  # not blank: lines, text, colours
    return arr


def _only(directory: Path, names: set[str]) -> None:
    assert {p.name for p in directory.iterdir()} == names  # no temp files left behind


def _curve(steps: range | list[int], rate: float) -> list[tuple[int, float]]:
    return [(s, 0.9 * (1 - np.exp(-s / rate))) for s in steps]


def _one_line(e: pytest.ExceptionInfo[ValueError]) -> None:
    assert str(e.value) and "\n" not in str(e.value)


# --- curves --------------------------------------------------------------------------------


@pytest.mark.parametrize("n_seeds", [1, 3])
def test_plot_curves_writes_png(tmp_path: Path, n_seeds: int) -> None:
    series = {
        "EmbCLIP": {s: _curve(range(0, 100_001, 10_000), 40_000 + 5_000 * s) for s in range(n_seeds)},
        "EmbCLIP-Codebook": {
            s: _curve(range(0, 100_001, 10_000), 20_000 + 5_000 * s) for s in range(n_seeds)
        },
    }
    out = plot_curves(series, tmp_path / "sr.png", title="train SR")
    assert out == tmp_path / "sr.png"
    _assert_picture(out)
    _only(tmp_path, {"sr.png"})


@pytest.mark.fast
def test_a_model_has_one_colour_and_a_part_one_line_style_in_every_figure(tmp_path: Path) -> None:
    """Given in either order, EmbCLIP-Codebook is drawn in its own colour (tab10 orange), never EmbCLIP's blue."""
    assert MODEL_NAMES[:2] == ("EmbCLIP", "EmbCLIP-Codebook") and model_colour("EmbCLIP") != model_colour(
        "EmbCLIP-Codebook"
    )
    with pytest.raises(ValueError, match="unknown model 'CLIP'; allowed: EmbCLIP, EmbCLIP-Codebook"):
        model_colour("CLIP")
    assert [
        part_style(p)
        for p in (
            "Adaptation Module",
            "Entire Model {kickstart_coef=1}",
            "Entire Model + backbone",
            "pretraining",
        )
    ] == ["--", "-", "-.", "-"]
    orange = np.array([round(255 * c) for c in model_colour("EmbCLIP-Codebook")[:3]])
    blue = np.array([round(255 * c) for c in model_colour("EmbCLIP")[:3]])
    series = {"only codebook": {0: _curve(range(0, 100_001, 10_000), 3e4)}}
    arr = _pixels(
        plot_curves(
            series, tmp_path / "one.png", styles={"only codebook": ("EmbCLIP-Codebook", "pretraining")}
        )
    )
    near = lambda c: int((np.abs(arr.astype(int) - c).sum(-1) < 30).sum())
    assert near(orange) > 100 and near(blue) == 0  # without styles, the first series would be blue


def test_plot_curves_handles_mismatched_step_grids(tmp_path: Path) -> None:
    seeds = {
        0: _curve(range(0, 100_001, 10_000), 3e4),
        1: _curve(range(5_000, 120_001, 7_000), 3e4),
        2: _curve([0, 50_000, 95_000], 3e4),
    }
    out = plot_curves({"codebook": seeds}, tmp_path / "c.png", ylabel="SPL")
    _assert_picture(out)


def testmean_band_interpolates_on_union_within_overlap() -> None:
    # Seed 0 is y = x/10 at 0, 10, 20; seed 1 is y = 1 at 5, 15, 25. Overlap [5, 20]; union steps there: 5, 10, 15, 20.
    grid, mean, low, high = mean_band(
        "m", {0: [(0, 0.0), (10, 1.0), (20, 2.0)], 1: [(5, 1.0), (15, 1.0), (25, 1.0)]}
    )
    np.testing.assert_array_equal(grid, [5, 10, 15, 20])
    np.testing.assert_allclose(mean, [0.75, 1.0, 1.25, 1.5])  # seed 0 interpolates to 0.5, 1, 1.5, 2
    np.testing.assert_allclose(low, [0.5, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(high, [1.0, 1.0, 1.5, 2.0])


def testmean_band_sorts_and_keeps_the_last_value_of_a_repeated_step() -> None:
    grid, mean, _, _ = mean_band("m", {0: [(10, 1.0), (0, 0.0), (10, 3.0)]})
    np.testing.assert_array_equal(grid, [0, 10])
    np.testing.assert_allclose(mean, [0.0, 3.0])


@pytest.mark.parametrize(
    ("series", "match"),
    [
        ({}, "at least one series"),
        ({"a": {}}, "no seeds"),
        ({"a": {0: []}}, "no points"),
        ({"a": {0: [(0, 0.1), (10, float("nan"))]}}, "NaN"),
        ({"a": {0: [(0, 0.1), (10, 0.2)], 1: [(20, 0.1), (30, 0.2)]}}, "do not overlap"),
    ],
)
def test_plot_curves_rejects_bad_input(tmp_path: Path, series: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as e:
        plot_curves(series, tmp_path / "bad.png")
    _one_line(e)
    assert not list(tmp_path.iterdir())  # nothing written


# --- codebook heatmap ----------------------------------------------------------------------


def test_plot_usage_heatmap_writes_png(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    usages = {
        "pretrain (pybullet-houses)": rng.dirichlet(np.ones(256)),
        "adapted (sapien-scenes)": rng.dirichlet(np.full(256, 0.1)),
    }
    out = plot_usage_heatmap(usages, tmp_path / "usage.png", title="codebook usage")
    assert out == tmp_path / "usage.png"
    _assert_picture(out)
    _only(tmp_path, {"usage.png"})


def test_plot_usage_heatmap_draws_different_usages_differently(tmp_path: Path) -> None:
    uniform = np.full(256, 1 / 256)
    peaked = np.full(256, 0.5 / 255)
    peaked[37] = 0.5
    a = _pixels(plot_usage_heatmap({"model": uniform, "other": peaked}, tmp_path / "a.png"))
    b = _pixels(plot_usage_heatmap({"model": peaked, "other": uniform}, tmp_path / "b.png"))
    assert a.shape == b.shape
    assert (a != b).any(axis=2).mean() > 0.05  # whole panels differ, not just a stray pixel


def test_plot_usage_heatmap_non_square_k(tmp_path: Path) -> None:
    _assert_picture(
        plot_usage_heatmap({"K=200": np.random.default_rng(1).dirichlet(np.ones(200))}, tmp_path / "k200.png")
    )


@pytest.mark.parametrize(
    ("usages", "match"),
    [
        ({}, "at least one"),
        ({"a": np.full(256, 1 / 256), "b": np.full(128, 1 / 128)}, "one codebook size"),
        ({"a": np.full((16, 16), 1 / 256)}, "1-D"),
        ({"a": np.zeros(256)}, "not all zero"),
        ({"a": np.array([0.5, -0.5, 1.0])}, "non-negative"),
    ],
)
def test_plot_usage_heatmap_rejects_bad_input(tmp_path: Path, usages: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as e:
        plot_usage_heatmap(usages, tmp_path / "bad.png")
    _one_line(e)
    assert not list(tmp_path.iterdir())


# --- top-down grid -------------------------------------------------------------------------


def _png(path: Path, w: int, h: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path)
    return path


def test_plot_topdown_grid_scales_to_one_height(tmp_path: Path) -> None:
    a = _png(tmp_path / "a.png", 300, 200, 0)
    b = _png(tmp_path / "b.png", 200, 400, 1)  # taller: sets the height; a is scaled to 600 x 400
    out = plot_topdown_grid(
        [("EmbCLIP", a), ("EmbCLIP-Codebook, a caption far too long for its tile " * 3, b)],
        tmp_path / "grid.png",
    )
    arr = _assert_picture(out)
    h, w = arr.shape[:2]
    assert h > 400 and w > 600 + 200
    # A fixed height: both inputs scale the same way.
    arr2 = _pixels(plot_topdown_grid([("a", a), ("b", b)], tmp_path / "grid2.png", height=100))
    assert arr2.shape[1] < w and arr2.shape[0] < h
    _only(tmp_path, {"a.png", "b.png", "grid.png", "grid2.png"})


def test_a_long_caption_wraps_into_a_taller_band_and_loses_no_word(tmp_path: Path) -> None:
    from PIL import ImageDraw

    from transfer.report.plots import _font, _wrap

    a, b = _png(tmp_path / "a.png", 300, 200, 0), _png(tmp_path / "b.png", 300, 200, 1)
    label = "EmbCLIP-Codebook [sem_cnn] + DAgger {lr=0.001, kickstart=1, minibatches=4, teacher=explorer, goal_aux=1.0}, adapted"
    short = _pixels(plot_topdown_grid([("a", a), ("b", b)], tmp_path / "short.png"))
    long = _pixels(plot_topdown_grid([("a", a), (label, b)], tmp_path / "long.png"))
    assert long.shape[1] == short.shape[1] and long.shape[0] > short.shape[0]  # more lines, same width
    draw, font = ImageDraw.Draw(Image.new("RGB", (1, 1))), _font(14)
    lines = _wrap(draw, label, font, 300)
    assert len(lines) > 1 and " ".join(lines) == label
    assert all(draw.textlength(line, font=font) <= 300 for line in lines)


def test_plot_topdown_grid_of_draw_topdown_maps(tmp_path: Path) -> None:
    from domains.pybullet_houses.generator import generate_house
    from transfer.report.pictures import draw_topdown

    house = generate_house(100_003, "val")
    r = house.rooms[0]
    cx, cy = (r.x0 + r.x1) / 2, (r.y0 + r.y1) / 2
    maps = [
        (f"model {i}", draw_topdown(house, [(cx, cy, 0.0), (cx + 0.3 * i, cy, 0.0)], tmp_path / f"m{i}.png"))
        for i in (1, 2)
    ]
    _assert_picture(plot_topdown_grid(maps, tmp_path / "grid.png"))


def test_plot_topdown_grid_rejects_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least one image") as e:
        plot_topdown_grid([], tmp_path / "grid.png")
    _one_line(e)
    with pytest.raises(ValueError, match="height"):
        plot_topdown_grid([("a", _png(tmp_path / "a.png", 10, 10, 0))], tmp_path / "grid.png", height=0)
    with pytest.raises(FileNotFoundError):
        plot_topdown_grid([("missing", tmp_path / "missing.png")], tmp_path / "grid.png")


@pytest.mark.fast
def test_the_two_readings_of_the_adaptation_module_are_drawn_apart() -> None:
    """The scorer frozen (the paper's text) and trained (its caption) share a colour a model, never a line style."""
    from transfer.report.plots import part_style

    assert part_style("Adaptation Module (scorer frozen)") != part_style("Adaptation Module")
    assert part_style("Adaptation Module {rollout=16}") == part_style("Adaptation Module")
