"""A checkpoint folder's layout and integrity, without torch: what the registry checks (is a
checkpoint complete?) and the JSON both write, so that commands which only read the registry
(`transfer runs`, `export`, `plot`) never import torch. transfer.runs.checkpoints loads and saves.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any

from transfer.errors import UserError

MODEL, OPTIMIZER, CONFIG, META = "model.safetensors", "optimizer.pt", "config.json", "meta.json"
FORMAT = 1


class CheckpointError(UserError):
    """A checkpoint folder that is incomplete, corrupt, tampered with or unsafe to load."""


def checkpoint_dir(db: Path | str, run: str) -> Path:
    """Where a run's checkpoint folders live: beside the registry, in checkpoints/RUN/."""
    return Path(db).resolve().parent / "checkpoints" / run


def _json_default(value: Any) -> str:
    # Paths are the one non-JSON type a resolved config carries (model.backbone_weights).
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def to_json(value: Any, indent: int | None = None) -> str:
    """JSON for configs, summaries and metrics (shared with the registry); Paths become strings."""
    return json.dumps(value, sort_keys=True, indent=indent, default=_json_default)


def read_verified(path: Path) -> tuple[dict[str, Any], dict[str, bytes]]:
    """meta.json and the bytes of each file it lists, each checked against its sha256."""
    if path.name.startswith(".tmp-"):
        raise CheckpointError(f"checkpoint {path} was never finished (temporary folder)")
    try:
        meta = json.loads((path / META).read_text())
        digests: dict[str, str] = meta["sha256"]
        int(meta["step"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(
            f"checkpoint {path / META} is missing or malformed ({type(e).__name__})"
        ) from None
    if missing := {MODEL, OPTIMIZER, CONFIG} - set(digests):
        raise CheckpointError(f"checkpoint {path / META} lists no hash for {', '.join(sorted(missing))}")
    blobs: dict[str, bytes] = {}
    for name, digest in digests.items():
        try:
            # Read once and hash what is loaded, so the file cannot change between check and use.
            blobs[name] = (path / name).read_bytes()
        except OSError:
            raise CheckpointError(f"checkpoint file {path / name} is missing") from None
        if hashlib.sha256(blobs[name]).hexdigest() != digest:
            raise CheckpointError(
                f"checkpoint file {path / name} does not match its sha256 in meta.json (corrupt or modified)"
            )
    return meta, blobs


def is_complete(path: Path | str) -> bool:
    """Whether `path` is a finished checkpoint whose files all match their hashes."""
    try:
        read_verified(Path(path))
    except CheckpointError:
        return False
    return True


def copy_checkpoint(checkpoint: Path, folder: Path, step: int) -> Path:
    """A checkpoint folder copied to `folder/step-<step>/` (written aside, then renamed in), as a
    registry keeps one it did not train (a shipped agent, a pack)."""
    final = folder / f"step-{step:012d}"
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".tmp-step-{step:012d}-{secrets.token_hex(4)}"
    try:
        shutil.copytree(checkpoint, tmp)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
