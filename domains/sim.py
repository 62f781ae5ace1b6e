"""The one interface every simulator offers the ObjectNav task."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from domains.geometry import Pose
from domains.spec import House


@dataclass(frozen=True)
class Camera:
    """An egocentric pinhole camera. Defaults: ProcTHOR's LoCoBot (height 0.87 m, vertical FOV 63.45)."""

    resolution: int = 64
    # Visibility for success is judged on a segmentation of this size, whatever the frame size,
    # so that a small goal seen from 1 m counts the same at 16 px as at 256 px.
    visibility_resolution: int = 128
    height: float = 0.87
    vfov_deg: float = 63.45
    near: float = 0.02
    far: float = 30.0

    MIN_RESOLUTION = 16
    MAX_RESOLUTION = 1024


@dataclass(frozen=True)
class Frame:
    rgb: np.ndarray  # uint8 (H, W, 3)
    # int32 (H, W) object id of each pixel, -1 where no object is; None where the sim gives none
    ids: np.ndarray | None = None


class NavSim(Protocol):
    """Builds a house once, then renders egocentric frames for any pose in it."""

    camera: Camera

    def load(self, house: House) -> None: ...

    def render(self, pose: Pose, turn_deg: int) -> Frame: ...

    def visible(self, pose: Pose, turn_deg: int) -> dict[int, int]:
        """Object id -> pixels it covers in a `visibility_resolution` segmentation from `pose`."""
        ...

    def segment(self, pose: Pose, turn_deg: int) -> np.ndarray:
        """(R, R) int32 object ids of a `visibility_resolution` segmentation, -1 where no object is."""
        ...

    def close(self) -> None: ...


def relabel(ids: np.ndarray, mapping: dict[int, int]) -> np.ndarray:
    """Map each id through `mapping` (a renderer's body ids to object ids, objects to categories);
    ids it lacks, and negative ones, become -1. int32, the shape of `ids`."""
    table = np.full(max(max(mapping, default=0), int(ids.max(initial=0))) + 2, -1, dtype=np.int32)
    for key, value in mapping.items():
        table[key] = value
    return table[np.where(ids >= 0, ids, len(table) - 1)]  # the last slot is never a key: -1


def count_pixels(ids: np.ndarray) -> dict[int, int]:
    """Object id -> pixel count of a segmentation from `NavSim.segment` (-1, no object, left out)."""
    values, counts = np.unique(ids, return_counts=True)
    return {int(v): int(n) for v, n in zip(values, counts) if v >= 0}


class SimUnavailable(RuntimeError):
    """The simulator cannot run on this machine; the message says what to install, in one line."""
