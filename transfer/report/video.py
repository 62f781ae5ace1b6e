"""Episode videos: each step's egocentric frame beside the top-down map with the path so far, the
goal and the action just taken; an MP4 (imageio-ffmpeg's own ffmpeg, no system one) and a GIF for
pages that cannot play video. One frame per step, plus the first (the start, before any action).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

FPS = 8
BLOCK = 16  # H.264 wants sides that are multiples of 16; frames are padded to them
CAPTION_H = 24
PATH_COLOR, START_COLOR, AGENT_COLOR = (220, 40, 160), (50, 205, 50), (30, 30, 30)


def _pad(frame: np.ndarray, block: int = BLOCK) -> np.ndarray:
    h, w = frame.shape[:2]
    out = np.full((-(-h // block) * block, -(-w // block) * block, 3), 255, dtype=np.uint8)
    out[:h, :w] = frame
    return out


def compose(
    ego: np.ndarray,
    canvas: np.ndarray,
    to_pixels: Callable[[float, float], tuple[float, float]],
    path: Sequence[tuple[float, float, float]],
    caption: str,
) -> np.ndarray:
    """One video frame: the egocentric view (scaled to the map's height, nearest) beside the map with
    `path` (x, y, heading in degrees) drawn to its last pose, under a caption band."""
    height = canvas.shape[0]
    side = Image.fromarray(ego).resize((height, height), Image.Resampling.NEAREST)
    page = Image.new("RGB", (height + canvas.shape[1], height + CAPTION_H), "white")
    page.paste(side, (0, CAPTION_H))
    world = Image.fromarray(canvas)
    draw = ImageDraw.Draw(world)
    points = [to_pixels(x, y) for x, y, _ in path]
    if len(points) > 1:
        draw.line(points, fill=PATH_COLOR, width=3, joint="curve")
    sx, sy = points[0]
    draw.ellipse((sx - 5, sy - 5, sx + 5, sy + 5), fill=START_COLOR, outline="black")
    x, y, heading = path[-1]
    ax, ay = points[-1]
    tip = to_pixels(x + 0.45 * np.cos(np.radians(heading)), y + 0.45 * np.sin(np.radians(heading)))
    draw.line([(ax, ay), tip], fill=AGENT_COLOR, width=3)
    draw.ellipse((ax - 5, ay - 5, ax + 5, ay + 5), fill=AGENT_COLOR)
    page.paste(world, (height, CAPTION_H))
    ImageDraw.Draw(page).text((6, 3), caption, fill="black", font=ImageFont.load_default(size=16))
    return _pad(np.asarray(page))


GIF_FRAMES = 150  # a GIF past this keeps every k-th frame (and the last): megabytes, not tens


def gif_frames(count: int, most: int = GIF_FRAMES) -> list[int]:
    """Which of `count` video frames the GIF keeps: all up to `most`, else every k-th and the last."""
    step = max(1, -(-count // most))
    kept = list(range(0, count, step))
    return kept if kept[-1] == count - 1 else [*kept, count - 1]


def write_video(
    frames: Sequence[np.ndarray], mp4: Path, gif: Path | None = None, fps: int = FPS
) -> list[Path]:
    """Write `frames` (equal (H, W, 3) uint8, sides multiples of 16) as an MP4, and as a half-size GIF
    (`gif_frames` of them) where asked; each written beside its final path first, then moved in (never half a file)."""
    import imageio.v2 as imageio  # an MP4 writer only where a video is written

    written = []
    mp4.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{mp4.stem}.", suffix=".mp4", dir=mp4.parent)
    os.close(fd)
    try:
        with imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7, macro_block_size=BLOCK) as writer:
            for frame in frames:
                writer.append_data(frame)
        os.chmod(tmp, 0o644)  # mkstemp makes files private; outputs are meant to be shared
        os.replace(tmp, mp4)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    written.append(mp4)
    if gif is not None:
        keep = gif_frames(len(frames))
        small = [Image.fromarray(frames[i]).reduce(2) for i in keep]
        step = keep[1] - keep[0] if len(keep) > 1 else 1  # the same pace as the video
        fd, tmp = tempfile.mkstemp(prefix=f".{gif.stem}.", suffix=".gif", dir=gif.parent)
        os.close(fd)
        try:
            small[0].save(
                tmp, save_all=True, append_images=small[1:], duration=int(1000 * step / fps), loop=0
            )
            os.chmod(tmp, 0o644)
            os.replace(tmp, gif)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        written.append(gif)
    return written
