"""Semantic frames: the simulator's own category segmentation and depth, packed into a uint8 image.

A privileged observation for diagnosis (the `semantic_oracle` backbone reads it): it tells what
perfect perception would give the policy, so a learning curve on it bounds what any learned
backbone can reach with the same RL recipe. It travels through the same (R, R, 3) uint8 frame
slot as an RGB frame, so samplers, rollouts and evaluation carry it unchanged.

    channel 0: class: 0 floor, 1..16 the pretraining goal categories (GOAL_CATEGORIES order),
               17 any other object, 18 walls, ceilings and background
    channel 1: depth along the view axis in DEPTH_UNIT steps (255: 5.1 m or farther)
    channel 2: SEMANTIC_MARK everywhere, so a frame can be told from an RGB one

Pure numpy: the simulators give object ids and depth, this module alone turns them into frames.
"""

from __future__ import annotations

import numpy as np

from domains.spec import GOAL_CATEGORIES

FLOOR, OTHER, STRUCTURE = 0, len(GOAL_CATEGORIES) + 1, len(GOAL_CATEGORIES) + 2
N_CLASSES = STRUCTURE + 1  # 19
DEPTH_UNIT = 0.02  # metres a depth level: 2 cm resolution up to 5.1 m (the houses' rooms are at most ~6 m)
SEMANTIC_MARK = 77  # channel 2's constant: an RGB frame has it everywhere with a vanishing probability
# what a simulator's `semantic` ids use for floors and for everything else that is not an object
FLOOR_ID, STRUCTURE_ID = (
    -2,
    -1,
)


def class_table(categories: dict[int, str]) -> dict[int, int]:
    """Object id -> class (1..16 for a goal category, OTHER for furniture and distractors)."""
    index = {name: k + 1 for k, name in enumerate(GOAL_CATEGORIES)}
    return {oid: index.get(category, OTHER) for oid, category in categories.items()}


def semantic_frame(ids: np.ndarray, depth: np.ndarray, classes: dict[int, int]) -> np.ndarray:
    """(R, R) ids (object ids, FLOOR_ID, STRUCTURE_ID) and (R, R) depth in metres -> (R, R, 3) uint8 frame."""
    if ids.shape != depth.shape or ids.ndim != 2:
        raise ValueError(f"ids and depth must be the same (R, R) shape, got {ids.shape} and {depth.shape}")
    table = np.full(max(max(classes, default=0), int(ids.max(initial=0))) + 1, STRUCTURE, dtype=np.uint8)
    for oid, cls in classes.items():
        table[oid] = cls
    cls_map = np.where(
        ids >= 0, table[np.clip(ids, 0, None)], np.where(ids == FLOOR_ID, FLOOR, STRUCTURE)
    ).astype(np.uint8)
    # A NaN depth (a degenerate pixel of the renderer's buffer) becomes level 0, as the unguarded
    # cast gave on x86 in every run so far, now without the cast's warning and on any platform.
    levels = np.clip(np.rint(np.nan_to_num(depth, nan=0.0) / DEPTH_UNIT), 0, 255).astype(np.uint8)
    return np.stack([cls_map, levels, np.full_like(cls_map, SEMANTIC_MARK)], axis=-1)


def decode(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, R, 3) semantic frame -> (R, R) classes, (R, R) depth in metres (the inverse of `semantic_frame`, to 1 cm)."""
    return frame[..., 0].astype(np.int64), frame[..., 1].astype(np.float64) * DEPTH_UNIT


def is_semantic(frame: np.ndarray) -> bool:
    return bool(frame.ndim == 3 and frame.shape[-1] == 3 and np.all(frame[..., 2] == SEMANTIC_MARK))
