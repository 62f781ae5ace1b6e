"""Checkpoint folders: `step-<012d>/` with model.safetensors, optimizer.pt, config.json, meta.json.

A folder is written as `.tmp-step-...` and renamed into place, so a reader sees a whole checkpoint
or none; meta.json holds the sha256 of each file and loading verifies them. Nothing here unpickles
arbitrary objects: weights are safetensors and the optimizer state loads with `weights_only=True`.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from torch import Tensor

from transfer.errors import write_refused
from transfer.runs.folders import (
    CONFIG,
    FORMAT,
    META,
    MODEL,
    OPTIMIZER,
    CheckpointError,
    read_verified,
    to_json,
)


@dataclass
class Checkpoint:
    step: int
    model_state: dict[str, Tensor]
    optimizer_state: dict[str, Any]
    config: dict[str, Any]
    extra: dict[str, Any]
    path: Path | None = None


def _plain_tensors(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """CPU, contiguous tensors with no two sharing storage: what safetensors accepts."""
    out: dict[str, Tensor] = {}
    seen: set[int] = set()
    for name, t in state.items():
        t = t.detach().cpu().contiguous()
        ptr = t.untyped_storage().data_ptr()
        # Tied weights share one storage; safetensors refuses aliases, so the second copy is cloned.
        out[name] = t.clone() if ptr in seen and t.numel() else t
        seen.add(ptr)
    return out


def _reason(e: Exception) -> str:
    """One line out of a multi-paragraph loader error: torch's names the refused global."""
    found = re.search(r"Unsupported (?:global: GLOBAL [\w.]+|operand \d+)", str(e))
    return found.group(0) if found else (str(e).splitlines() or [type(e).__name__])[0]


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    # A rename is durable only once the directory holding it is synced.
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _optimizer_bytes(optimizer_state: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    torch.save(optimizer_state, buf)
    data = buf.getvalue()
    # Refuse at save time what load_checkpoint would refuse later: only tensors and plain Python.
    try:
        torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(
            f"optimizer state holds more than tensors and plain Python: {_reason(e)}"
        ) from None
    return data


def _megabytes(blobs: dict[str, bytes]) -> str:
    return f"{sum(len(b) for b in blobs.values()) / 1e6:.1f}" if blobs else "?"


def save_checkpoint(
    dir: Path,
    step: int,
    model_state: dict[str, Tensor],
    optimizer_state: dict[str, Any],
    config: dict[str, Any],
    extra: dict[str, Any],
) -> Path:
    """Write `dir/step-<step:012d>/` atomically and return it; an existing folder for the step is replaced."""
    dir = Path(dir)
    final = dir / f"step-{step:012d}"
    # Not tempfile.mkdtemp: its 0700 mode would stay on the final folder; mkdir honours the umask.
    tmp, old = dir / f".tmp-step-{step:012d}-{secrets.token_hex(4)}", None
    try:
        dir.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    except OSError as e:
        raise (write_refused(e, final) or e) from None
    blobs: dict[str, bytes] = {}
    try:
        blobs = {
            MODEL: safetensors.torch.save(_plain_tensors(model_state)),
            OPTIMIZER: _optimizer_bytes(optimizer_state),
            CONFIG: to_json(config, indent=1).encode(),
        }
        for name, data in blobs.items():
            _write(tmp / name, data)
        meta = {
            "format": FORMAT,
            "step": int(step),
            "extra": extra,
            "sha256": {n: hashlib.sha256(d).hexdigest() for n, d in blobs.items()},
        }
        _write(tmp / META, to_json(meta, indent=1).encode())
        _fsync_dir(tmp)
        # A directory cannot be renamed over a non-empty one: move the old one aside first. A crash
        # in between leaves no folder for this step, and readers fall back to the previous step.
        old = dir / f".old-{tmp.name}" if final.exists() else None
        if old:
            os.rename(final, old)
        os.rename(tmp, final)
        _fsync_dir(dir)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if old and old.exists() and not final.exists():
            os.rename(old, final)  # put the previous save of this step back
        refused = (
            write_refused(e, final, f"a checkpoint needs about {_megabytes(blobs)} MB here")
            if isinstance(e, OSError)
            else None
        )
        if refused is not None:
            raise refused from None
        raise
    if old:
        shutil.rmtree(old, ignore_errors=True)
    return final


def load_checkpoint(path: Path | str) -> Checkpoint:
    """Verify and load a checkpoint folder; any problem raises CheckpointError naming the file."""
    path = Path(path)
    meta, blobs = read_verified(path)
    try:
        model_state = safetensors.torch.load(blobs[MODEL])
    except Exception as e:  # safetensors raises its own (Rust) error type for any bad header
        raise CheckpointError(
            f"checkpoint file {path / MODEL} is not a safetensors file: {_reason(e)}"
        ) from None
    try:
        # weights_only: a pickle naming any other global (a class, os.system) is refused, not run.
        optimizer_state = torch.load(io.BytesIO(blobs[OPTIMIZER]), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError or EOFError depending on the damage
        raise CheckpointError(
            f"checkpoint file {path / OPTIMIZER} is not a plain tensor pickle: {_reason(e)}"
        ) from None
    try:
        config = json.loads(blobs[CONFIG])
    except ValueError:
        raise CheckpointError(f"checkpoint file {path / CONFIG} is not JSON") from None
    return Checkpoint(int(meta["step"]), model_state, optimizer_state, config, meta.get("extra") or {}, path)
