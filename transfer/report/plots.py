"""Figures for comparing agents: training curves over seeds, codebook usage heatmaps, map grids.

Like pictures.py, everything renders off-screen (matplotlib's Agg canvas, pillow) and every PNG is
written atomically through transfer.io.atomic_write_bytes; each function returns the path it wrote.
Inputs are plain numbers the caller read from the registry, so these functions touch no database.
"""

from __future__ import annotations

import io
import math
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib import colormaps, font_manager
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import PowerNorm
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter
from PIL import Image, ImageDraw, ImageFont

from transfer.codebook_stats import dead_codes, perplexity, usage_grid
from transfer.config import MODELS
from transfer.io import atomic_write_bytes

# One colour a model and one line style a fine-tuned part, in every figure this project draws:
# the model's slot in MODELS picks its tab10 colour (EmbCLIP blue, EmbCLIP-Codebook orange), and
# the paper's row names pick the style. Figures that do not know a series' model fall back to
# the order they were given.
MODEL_NAMES: tuple[str, ...] = tuple(name for _, name in MODELS.values())
# matplotlib's line styles: a name, or (offset, (on, off, ...)) dashes
LineStyle = str | tuple[int, tuple[int, ...]]
PART_STYLES: tuple[tuple[str, LineStyle], ...] = (
    ("Entire Model + backbone", "-."),
    ("Entire Model", "-"),
    ("Adaptation Module (scorer frozen)", (0, (5, 2, 1, 2))),  # the text's reading, beside the caption's
    ("Adaptation Module", "--"),
    ("Zero-shot", ":"),
    ("pretraining", "-"),
)


def model_colour(model: str) -> tuple[float, float, float, float]:
    """The colour of a paper model name (`transfer.config.MODELS`); ValueError for another name."""
    if model not in MODEL_NAMES:
        raise ValueError(f"unknown model {model!r}; allowed: {', '.join(MODEL_NAMES)}")
    return colormaps["tab10"](MODEL_NAMES.index(model))


def part_style(part: str) -> LineStyle:
    """The line style of a fine-tuned part by the paper's row name it starts with ("-" for pretraining and others)."""
    return next((style for name, style in PART_STYLES if part.startswith(name)), "-")


UNIT_INTERVAL_YLABELS = frozenset({"SR"})  # metrics drawn on a fixed 0..1 axis so figures compare
GRID_PAD = 24  # pixels around and between the tiles of a top-down grid
CAPTION_BG = (255, 255, 255)


def _figure_png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")  # a legend wider than the figure is kept whole
    fig.clear()
    return buf.getvalue()


# --- training curves -----------------------------------------------------------------------


def _seed_curve(label: str, seed: int, points: Sequence[tuple[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    """One seed's points as sorted (steps, values); a step logged twice keeps its last value."""
    if len(points) == 0:
        raise ValueError(f"series {label!r} seed {seed} has no points")
    by_step: dict[float, float] = {}
    for step, value in points:  # last write wins: a resumed run re-logs the step it resumed from
        by_step[float(step)] = float(value)
    steps = np.array(sorted(by_step))
    values = np.array([by_step[s] for s in steps])
    if not (np.all(np.isfinite(steps)) and np.all(np.isfinite(values))):
        raise ValueError(f"series {label!r} seed {seed} has NaN or infinite steps or values")
    return steps, values


def mean_band(
    label: str, seeds: Mapping[int, Sequence[tuple[int, float]]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(grid, mean, low, high) over seeds, on the union of their steps within the range all cover.

    Seeds log at different steps (rollout lengths, resumed runs), so each curve is linearly
    interpolated onto a shared grid; outside the overlap a mean would silently mix fewer seeds.
    """
    if not seeds:
        raise ValueError(f"series {label!r} has no seeds")
    curves = [_seed_curve(label, seed, pts) for seed, pts in seeds.items()]
    lo, hi = max(s[0] for s, _ in curves), min(s[-1] for s, _ in curves)
    if lo > hi:
        raise ValueError(
            f"series {label!r}: the seeds' step ranges do not overlap (latest start {lo:g} > earliest end {hi:g})"
        )
    union = np.unique(np.concatenate([s for s, _ in curves]))
    grid = union[(union >= lo) & (union <= hi)]
    ys = np.stack([np.interp(grid, s, v) for s, v in curves])  # (n_seeds, len(grid))
    return grid, ys.mean(axis=0), ys.min(axis=0), ys.max(axis=0)


def plot_curves(
    series: Mapping[str, Mapping[int, Sequence[tuple[int, float]]]],
    out: Path,
    *,
    ylabel: str = "SR",
    title: str | None = None,
    styles: Mapping[str, tuple[str, str]] | None = None,
) -> Path:
    """Training curves: per label, the mean over seeds and (2+ seeds) a min..max band; returns `out`.

    `series` maps label (model) -> seed -> [(step, value), ...]. Seeds may use different steps.
    `styles` maps a label to its (paper model, fine-tuned part): its colour and line style.
    """
    if not series:
        raise ValueError("plot_curves needs at least one series")
    # validate before drawing
    curves = {label: (mean_band(label, seeds), len(seeds)) for label, seeds in series.items()}
    fig = Figure(figsize=(7.0, 4.2), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colors = colormaps["tab10"]
    for i, (label, ((grid, mean, low, high), n)) in enumerate(curves.items()):
        model, part = (styles or {}).get(label, (None, ""))
        color = model_colour(model) if model is not None else colors(i % 10)
        marker = "o" if len(grid) == 1 else None  # a single point would draw nothing as a line
        ax.plot(
            grid,
            mean,
            color=color,
            ls=part_style(part),
            lw=2,
            marker=marker,
            label=f"{label} ({n} seed{'s' if n != 1 else ''})",
        )
        if n >= 2:
            ax.fill_between(grid, low, high, color=color, alpha=0.2, lw=0)
    if ylabel in UNIT_INTERVAL_YLABELS:
        ax.set_ylim(0.0, 1.0)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 2M, 500k: training steps run to millions
    ax.set_xlabel("training steps")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    # Below the axes, not inside: labels that name every switch ("EmbCLIP [sem_cnn] + DAgger {...}")
    # are wider than the axes, and inside them ran off the figure's edge.
    fig.legend(fontsize=7, loc="outside lower center", frameon=False)
    if title is not None:
        ax.set_title(title, fontsize=11)
    return atomic_write_bytes(Path(out), _figure_png(fig))


# --- codebook usage ------------------------------------------------------------------------


def plot_usage_heatmap(usages: Mapping[str, np.ndarray], out: Path, *, title: str | None = None) -> Path:
    """One heatmap of mean code probability per entry (K codes on a near-square grid); returns `out`.

    The colour scale is shared (0 .. the largest usage of any panel), so a collapsed codebook shows
    as a few bright cells against dark ones rather than each panel stretching to its own range. It
    is a square-root scale: one hot code can be 40x the uniform 1/K, and on a linear scale it would
    paint every evenly used codebook the same flat dark colour.
    """
    if not usages:
        raise ValueError("plot_usage_heatmap needs at least one usage vector")
    dists: dict[str, np.ndarray] = {}
    for name, u in usages.items():
        a = np.asarray(u, dtype=np.float64)
        if a.ndim != 1 or a.size == 0:
            raise ValueError(f"usage {name!r} must be a non-empty 1-D array of K codes, got shape {a.shape}")
        if not np.all(np.isfinite(a)) or np.any(a < 0) or a.sum() <= 0:
            raise ValueError(f"usage {name!r} must be finite, non-negative and not all zero")
        dists[name] = a / a.sum()
    ks = {name: a.size for name, a in dists.items()}
    if len(set(ks.values())) > 1:
        raise ValueError(
            f"usages must share one codebook size K, got {', '.join(f'{n}: {k}' for n, k in ks.items())}"
        )
    k = next(iter(ks.values()))
    vmax = max(float(a.max()) for a in dists.values())
    n = len(dists)
    fig = Figure(figsize=(3.3 * n + 1.1, 3.9 if title else 3.6), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, n, squeeze=False)[0]
    cmap = colormaps["viridis"].with_extremes(bad=(0.85, 0.85, 0.85))  # NaN padding cells in light grey
    norm = PowerNorm(gamma=0.5, vmin=0.0, vmax=vmax)  # one norm object: the panels share it
    im = None
    for ax, (name, a) in zip(axes, dists.items()):
        im = ax.imshow(usage_grid(a), cmap=cmap, norm=norm, interpolation="nearest")
        ax.set_xticks([])
        ax.set_yticks([])
        # Wrapped: an agent's label names every switch it was trained with, longer than a panel is wide.
        ax.set_title(
            f"{textwrap.fill(name, 40, break_on_hyphens=False)}\nperplexity {perplexity(a):.1f} / {k}, {dead_codes(a)} dead",
            fontsize=9,
        )
    assert im is not None  # dists is not empty (checked above)
    fig.colorbar(
        im,
        ax=list(axes),
        fraction=0.046 if n == 1 else 0.03,
        pad=0.02,
        label="mean code probability (sqrt scale)",
    )
    if title is not None:
        fig.suptitle(title, fontsize=11)
    return atomic_write_bytes(Path(out), _figure_png(fig))


# --- top-down grid -------------------------------------------------------------------------


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """DejaVu Sans, which matplotlib ships, so captions match the figures' own text."""
    try:
        return ImageFont.truetype(font_manager.findfont("DejaVu Sans", fallback_to_default=True), size)
    except (OSError, ValueError):
        try:
            return ImageFont.load_default(size=size)
        except TypeError:  # pillow < 10.1 has one bitmap size
            return ImageFont.load_default()


def _wrap(
    draw: ImageDraw.ImageDraw, text: str, font: ImageFont.ImageFont | ImageFont.FreeTypeFont, width: float
) -> list[str]:
    """`text` in lines of whole words that fit `width` pixels (a word wider than that is a line of its own)."""
    lines: list[str] = []
    for word in text.split():
        if lines and draw.textlength(f"{lines[-1]} {word}", font=font) <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines or [""]


def plot_topdown_grid(images: Sequence[tuple[str, Path]], out: Path, *, height: int | None = None) -> Path:
    """Existing PNGs side by side, each scaled to one height with its caption above; returns `out`.

    `images` is [(caption, path), ...], e.g. one draw_topdown map per model. `height` defaults to
    the tallest image, so nothing is shrunk below the resolution it was drawn at.
    """
    if not images:
        raise ValueError("plot_topdown_grid needs at least one image")
    if height is not None and height < 1:
        raise ValueError(f"height must be a positive number of pixels, got {height}")
    tiles: list[tuple[str, Image.Image]] = []
    for caption, path in images:
        with Image.open(Path(path)) as opened:
            tiles.append((str(caption), opened.convert("RGB")))
    h = height or max(img.height for _, img in tiles)
    scaled = [
        (c, img.resize((max(1, round(img.width * h / img.height)), h), Image.Resampling.LANCZOS))
        for c, img in tiles
    ]
    font = _font(max(14, h // 40))
    line = math.ceil(font.size * 1.3) if hasattr(font, "size") else 18
    # Captions wrap rather than being cut: an agent's label names every switch it was trained with.
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    captions = [_wrap(measure, caption, font, img.width) for caption, img in scaled]
    band = line * max(len(c) for c in captions) + line // 2  # caption band above each tile
    width = sum(img.width for _, img in scaled) + GRID_PAD * (len(scaled) + 1)
    sheet = Image.new("RGB", (width, h + band + 2 * GRID_PAD), CAPTION_BG)
    draw = ImageDraw.Draw(sheet)
    x = GRID_PAD
    for lines, (_, img) in zip(captions, scaled):
        sheet.paste(img, (x, GRID_PAD + band))
        for i, text in enumerate(lines):
            draw.text(
                (x + img.width / 2, GRID_PAD + line // 4 + i * line + line / 2),
                text,
                fill=(0, 0, 0),
                font=font,
                anchor="mm",
            )
        x += img.width + GRID_PAD
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    return atomic_write_bytes(Path(out), buf.getvalue())
