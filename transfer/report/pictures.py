"""Pictures of episodes: a top-down map of a house with the agent's path, and frame sheets.

Everything renders off-screen (matplotlib's Agg canvas, pillow) and every file is written
atomically (a temp file in the same directory, then os.replace), so a reader never sees half a PNG.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from PIL import Image, ImageDraw, ImageFont

from domains.spec import GOAL_CATEGORIES, House, object_aabb
from transfer.io import atomic_write_bytes

WALL_COLOR = (0.22, 0.22, 0.24)
OTHER_COLOR = (0.55, 0.55, 0.55)
GOLD = (0.95, 0.72, 0.05)
STRIP_PAD = 2  # pixels around and between tiles of a frame strip
STRIP_LABEL_H = 12  # pixels of label band under each tile, when labels are given


def _category_color(category: str) -> tuple[float, float, float]:
    i = GOAL_CATEGORIES.index(category) if category in GOAL_CATEGORIES else hash(category) % 20
    r, g, b, _ = colormaps["tab20"](i % 20)
    return (r, g, b)


def _label_y(
    placed: list[tuple[float, float, float, float]], cx: float, cy: float, hw: float, hh: float
) -> float:
    """The y nearest `cy` where a label box (half-sizes hw, hh) clears every placed label; records it."""
    y = cy
    for k in (0, 1, -1, 2, -2, 3, -3):
        y = cy + 2 * k * hh
        if all(abs(cx - px) >= hw + pw or abs(y - py) >= hh + ph for px, py, pw, ph in placed):
            break
    placed.append((cx, y, hw, hh))
    return y


def _house_figure(
    house: House,
    goal_category: str | None,
    free: np.ndarray | None,
    free_origin: tuple[float, float],
    free_cell: float,
) -> tuple[Figure, Any]:
    """A figure with `house` drawn from above (rooms, walls, furniture, goals): the map under a path."""
    bx0, by0, bx1, by1 = house.bounds
    w, h = bx1 - bx0, by1 - by0
    scale = 8.0 / max(w, h)
    fig = Figure(figsize=(max(w * scale, 4.0) + 1.6, max(h * scale, 4.0) + 0.8), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_aspect("equal")
    ax.set_xlim(bx0 - 0.3, bx1 + 0.3)
    ax.set_ylim(by0 - 0.3, by1 + 0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    for room in house.rooms:
        ax.add_patch(
            Rectangle(
                (room.x0, room.y0),
                room.x1 - room.x0,
                room.y1 - room.y0,
                facecolor=room.floor_color,
                edgecolor="none",
                zorder=0,
            )
        )
        ax.text(
            room.x0 + 0.15,
            room.y1 - 0.15,
            room.kind,
            fontsize=7,
            style="italic",
            color="white",
            ha="left",
            va="top",
            zorder=6,
            bbox=dict(boxstyle="round,pad=0.15", facecolor="black", alpha=0.35, edgecolor="none"),
        )
    if free is not None:
        blocked = np.zeros((*free.shape, 4))
        blocked[~free.astype(bool)] = (0.0, 0.0, 0.0, 0.14)
        fh, fw = free.shape
        ox, oy = free_origin
        im = ax.imshow(
            blocked,
            origin="lower",
            extent=(ox, ox + fw * free_cell, oy, oy + fh * free_cell),
            interpolation="nearest",
            zorder=1,
        )
        # the grid may overhang the house
        im.set_clip_path(Rectangle((bx0, by0), w, h, transform=ax.transData))
    for wall in house.walls:
        ax.add_patch(
            Rectangle(
                (wall.x0, wall.y0),
                wall.x1 - wall.x0,
                wall.y1 - wall.y0,
                facecolor=WALL_COLOR,
                edgecolor="none",
                zorder=2,
            )
        )
    m_per_pt = 1.2 / (72 * scale)  # metres per typographic point, roughly (the axes get ~1/1.2 of the width)
    placed: list[tuple[float, float, float, float]] = []
    # Furniture first, goals on top of it (goal objects often stand on a table).
    for obj in sorted(house.objects, key=lambda o: (o.role == "goal", o.category == goal_category)):
        (x0, y0, _), (x1, y1, _) = object_aabb(obj)
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        if obj.role != "goal":
            ax.add_patch(
                Rectangle(
                    (x0, y0),
                    x1 - x0,
                    y1 - y0,
                    facecolor=OTHER_COLOR,
                    alpha=0.75,
                    edgecolor=(0.35, 0.35, 0.35),
                    lw=0.6,
                    zorder=3,
                )
            )
        elif obj.category == goal_category:
            ax.add_patch(
                Rectangle(
                    (x0, y0),
                    x1 - x0,
                    y1 - y0,
                    facecolor=_category_color(obj.category),
                    alpha=0.9,
                    edgecolor=GOLD,
                    lw=3,
                    zorder=5,
                )
            )
            if max(x1 - x0, y1 - y0) < 0.4:  # a ring keeps a small target findable
                ax.plot(cx, cy, "o", ms=16, mfc="none", mec=GOLD, mew=2.5, zorder=5)
            ly = _label_y(
                placed,
                cx,
                max(y1, cy + 0.2) + 0.05 + 6 * m_per_pt,
                0.3 * 8 * len(obj.category) * m_per_pt,
                6 * m_per_pt,
            )
            ax.text(
                cx,
                ly,
                obj.category,
                fontsize=8,
                fontweight="bold",
                ha="center",
                va="center",
                zorder=8,
                bbox=dict(boxstyle="round,pad=0.15", facecolor=GOLD, alpha=0.9, edgecolor="none"),
            )
        else:
            ax.add_patch(
                Rectangle(
                    (x0, y0),
                    x1 - x0,
                    y1 - y0,
                    facecolor=_category_color(obj.category),
                    alpha=0.55,
                    edgecolor=(0.2, 0.2, 0.2),
                    lw=0.5,
                    zorder=4,
                )
            )
            ly = _label_y(placed, cx, cy, 0.3 * 6 * len(obj.category) * m_per_pt, 4.5 * m_per_pt)
            ax.text(
                cx,
                ly,
                obj.category,
                fontsize=6,
                ha="center",
                va="center",
                zorder=7,
                bbox=dict(boxstyle="round,pad=0.1", facecolor="white", alpha=0.6, edgecolor="none"),
            )
    return fig, ax


def _finish_map(
    fig: Figure, ax: Any, handles: list[Patch | Line2D], goal_category: str | None, title: str
) -> None:
    """A map's legend (`handles`, then the goal's and the furniture's patches) below it, and its title."""
    if goal_category is not None:
        handles.append(
            Patch(
                facecolor=_category_color(goal_category),
                edgecolor=GOLD,
                lw=2.5,
                label=f"goal: {goal_category}",
            )
        )
    handles.append(Patch(facecolor=OTHER_COLOR, label="furniture / distractor"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    ax.set_title(title, fontsize=10)
    fig.tight_layout(rect=(0.0, 0.3 / fig.get_figheight(), 1.0, 1.0))  # room for the legend below


def draw_topdown(
    house: House,
    trajectory: Sequence[tuple[float, float, float]],
    out: Path,
    *,
    goal_category: str | None = None,
    success: bool | None = None,
    free: np.ndarray | None = None,
    free_origin: tuple[float, float] = (0, 0),
    free_cell: float = 0.05,
    title: str | None = None,
) -> Path:
    """A top-down PNG of `house` with the agent's (x, y, yaw_deg) path; returns `out`."""
    fig, ax = _house_figure(house, goal_category, free, free_origin, free_cell)
    handles: list[Patch | Line2D] = []
    traj = np.asarray(trajectory, dtype=float).reshape(-1, 3)
    if len(traj):
        if len(traj) > 1:
            seg = np.stack([traj[:-1, :2], traj[1:, :2]], axis=1)
            lc = LineCollection(list(seg), cmap="plasma", linewidths=2.2, zorder=9)
            lc.set_array(np.arange(len(seg), dtype=float))
            ax.add_collection(lc)
            if len(seg) > 1:  # one segment has no range of steps to show
                fig.colorbar(lc, ax=ax, fraction=0.035, pad=0.02, label="step")
        sx, sy, _ = traj[0]
        ex, ey, eyaw = traj[-1]
        ax.plot(sx, sy, "o", ms=9, color="limegreen", mec="black", zorder=10)
        handles.append(Line2D([], [], marker="o", ls="", color="limegreen", mec="black", label="start"))
        end_style = {
            True: ("*", 15, "limegreen", "end (success)"),
            False: ("X", 11, "red", "end (failure)"),
            None: ("D", 8, "royalblue", "end"),
        }[success]
        ax.plot(ex, ey, end_style[0], ms=end_style[1], color=end_style[2], mec="black", zorder=11)
        handles.append(
            Line2D(
                [],
                [],
                marker=end_style[0],
                ls="",
                ms=10 if success else 7,
                color=end_style[2],
                mec="black",
                label=end_style[3],
            )
        )
        yaw = math.radians(eyaw)
        if math.isfinite(yaw):  # NaN: the caller knows positions only, so no heading is drawn
            ax.annotate(
                "",
                xy=(ex + 0.45 * math.cos(yaw), ey + 0.45 * math.sin(yaw)),
                xytext=(ex, ey),
                zorder=12,
                arrowprops=dict(arrowstyle="-|>", color="black", lw=1.5, mutation_scale=12),
            )
    if title is None:
        outcome = {True: "success", False: "failure", None: "outcome n/a"}[success]
        title = f"house {house.seed} ({house.split})  |  goal: {goal_category or '-'}  |  {outcome}  |  {max(len(traj) - 1, 0)} steps"
    _finish_map(fig, ax, handles, goal_category, title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    fig.clear()
    return atomic_write_bytes(Path(out), buf.getvalue())


def topdown_canvas(
    house: House,
    goal_category: str | None,
    title: str,
    free: np.ndarray | None = None,
    free_origin: tuple[float, float] = (0, 0),
    free_cell: float = 0.05,
) -> tuple[np.ndarray, Callable[[float, float], tuple[float, float]]]:
    """The map of `draw_topdown` without a path, as an (H, W, 3) uint8 image, and the function from
    metres (x, y) to its pixels (column, row): what a video draws each step's path onto."""
    fig, ax = _house_figure(house, goal_category, free, free_origin, free_cell)
    _finish_map(fig, ax, [], goal_category, title)
    canvas = fig.canvas
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[:, :, :3].copy()  # type: ignore[attr-defined]
    height = rgb.shape[0]
    transform = ax.transData.frozen()  # display pixels, origin at the bottom left
    fig.clear()

    def to_pixels(x: float, y: float) -> tuple[float, float]:
        px, py = transform.transform((x, y))
        return float(px), float(height - py)

    return rgb, to_pixels


def _to_rgb(frame: np.ndarray) -> np.ndarray:
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    return np.ascontiguousarray(a[:, :, :3])


def _png_bytes(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def save_frames(frames: Sequence[np.ndarray], out_dir: Path, prefix: str = "frame") -> list[Path]:
    """Each frame (uint8 HxWx3) as `{prefix}_{index:04d}.png` in `out_dir`; returns the paths."""
    out_dir = Path(out_dir)
    digits = max(4, len(str(max(len(frames) - 1, 0))))
    return [
        atomic_write_bytes(out_dir / f"{prefix}_{i:0{digits}d}.png", _png_bytes(Image.fromarray(_to_rgb(f))))
        for i, f in enumerate(frames)
    ]


def frame_strip(
    frames: Sequence[np.ndarray],
    out: Path,
    *,
    columns: int = 8,
    scale: int = 2,
    labels: Sequence[str] | None = None,
) -> Path:
    """A contact sheet: frames upscaled (nearest) by `scale`, `columns` a row, optional label under each.

    Size: width = cols*W*scale + (cols+1)*STRIP_PAD, height = rows*(H*scale + label band) + (rows+1)*STRIP_PAD,
    where cols = min(columns, len(frames)) and the label band is STRIP_LABEL_H pixels when labels are given.
    """
    if not frames:
        raise ValueError("frame_strip needs at least one frame")
    if labels is not None and len(labels) != len(frames):
        raise ValueError(f"{len(labels)} labels for {len(frames)} frames")
    tiles = [_to_rgb(f) for f in frames]
    th, tw = tiles[0].shape[0] * scale, tiles[0].shape[1] * scale
    cols = max(1, min(columns, len(tiles)))
    rows = math.ceil(len(tiles) / cols)
    band = STRIP_LABEL_H if labels is not None else 0
    sheet = Image.new(
        "RGB",
        (cols * tw + (cols + 1) * STRIP_PAD, rows * (th + band) + (rows + 1) * STRIP_PAD),
        (255, 255, 255),
    )
    draw = ImageDraw.Draw(sheet)
    try:
        font: ImageFont.ImageFont | ImageFont.FreeTypeFont = ImageFont.load_default(size=10)
    except TypeError:  # pillow < 10.1
        font = ImageFont.load_default()
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        x, y = STRIP_PAD + c * (tw + STRIP_PAD), STRIP_PAD + r * (th + band + STRIP_PAD)
        sheet.paste(Image.fromarray(tile).resize((tw, th), Image.Resampling.NEAREST), (x, y))
        if labels is not None:
            text = str(labels[i])
            while text and draw.textlength(text, font=font) > tw:
                text = text[:-1]
            draw.text((x + tw / 2, y + th + band / 2), text, fill=(0, 0, 0), font=font, anchor="mm")
    return atomic_write_bytes(Path(out), _png_bytes(sheet))
