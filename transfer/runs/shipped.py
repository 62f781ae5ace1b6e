"""Pretrained agents that ship with transfer: `pretrained:NAME` names one wherever a finished
pretrain run is accepted (`adapt --from`, `sweep --from`, `eval --run`), with no registry that
trained it.

Each lives in `transfer/pretrained/NAME/` (or under `$TRANSFER_PRETRAINED`, a folder of your
own): `checkpoint/`, a checkpoint folder as training writes one (model.safetensors, config.json
with the resolved config, meta.json with each file's sha256; the optimizer state is left out),
and `provenance.json`: the command that trained it, the commit, env steps, its val scores, and
the sha256 of its model.safetensors. An agent with no provenance, or whose files do not match
their hashes, is refused.

On first use in a registry the agent is imported as a finished pretrain run (keyed by its name
and weights' sha256) with a copy of its checkpoint in the registry's own folder, so every
adaptation and evaluation of it keeps its lineage (`transfer runs`), even after the shipped
folder moves or is replaced. Torch-free: this runs before anything is loaded.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from transfer.config import Config, stored_config
from transfer.errors import UserError
from transfer.metric_names import TRAIN_SR
from transfer.runs.folders import (
    CONFIG,
    MODEL,
    CheckpointError,
    checkpoint_dir,
    copy_checkpoint,
    read_verified,
)
from transfer.runs.store import RunStore

PREFIX = "pretrained:"
ROOT_ENV = "TRANSFER_PRETRAINED"
PACKAGE_ROOT = Path(__file__).resolve().parents[1] / "pretrained"
PROVENANCE, CHECKPOINT = "provenance.json", "checkpoint"
NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,39}")
CURVE_POINTS = 200
CURVE_METRIC = TRAIN_SR


class ValScores(BaseModel):
    """The val evaluation an agent shipped with, in the registry's summary keys."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    success_rate: float
    spl: float
    episodes: int


class Stage(BaseModel):
    """A run an agent was branched from (`pretrain --branch`): the part of its training done there."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    run: str
    command: str
    commit: str
    until_step: int  # the checkpoint the next stage began from


class Provenance(BaseModel):
    """What `provenance.json` must say about a shipped agent."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    model: str  # its label in tables: the paper's name and any switch it was trained with
    command: str  # reproduces the training run (after the stages in `branched_from`, if any)
    commit: str
    env_steps: int
    val: ValScores
    sha256: str  # of checkpoint/model.safetensors
    source_run: str  # its run id in the registry it was trained in
    made: str  # ISO date
    # What `transfer plot` draws of the pretraining, which an importing registry cannot recompute:
    # the train SR curve (last 100 episodes, at most CURVE_POINTS points) and, for a codebook
    # agent, the mean code usage of the val evaluation above.
    curve: tuple[tuple[int, float], ...] = ()
    codebook_usage: tuple[float, ...] | None = None
    # The runs the training run was branched from, oldest first: each one's command and commit
    # up to the checkpoint the next began from. Empty for an agent trained in one run.
    branched_from: tuple[Stage, ...] = ()


def shipped_root() -> Path:
    """The folder of shipped agents: $TRANSFER_PRETRAINED if set, else the package's own."""
    return Path(os.environ[ROOT_ENV]) if os.environ.get(ROOT_ENV) else PACKAGE_ROOT


def shipped_names(root: Path | None = None) -> list[str]:
    root = shipped_root() if root is None else root
    return (
        sorted(p.name for p in root.iterdir() if p.is_dir() and NAME.fullmatch(p.name))
        if root.is_dir()
        else []
    )


def is_shipped(ref: str) -> bool:
    return ref.startswith(PREFIX)


def _allowed() -> str:
    names = shipped_names()
    return f"allowed: {', '.join(PREFIX + n for n in names)}" if names else f"none ships in {shipped_root()}"


def read_shipped(ref: str) -> tuple[Provenance, Path, int, dict[str, Any]]:
    """`pretrained:NAME` -> (its provenance, checkpoint folder, step, resolved config), every hash
    and field checked; else a one-line UserError."""
    name = ref.removeprefix(PREFIX)
    folder = shipped_root() / name
    if not NAME.fullmatch(name) or not folder.is_dir():
        raise UserError(f"{ref}: no such shipped agent; {_allowed()}")
    try:
        raw = json.loads((folder / PROVENANCE).read_text())
    except OSError:
        raise UserError(
            f"{ref}: refused, {folder / PROVENANCE} is missing (a shipped agent needs its command, commit, env steps, val SR and sha256)"
        ) from None
    except ValueError:
        raise UserError(f"{ref}: refused, {folder / PROVENANCE} is not JSON") from None
    try:
        prov = Provenance.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        raise UserError(
            f"{ref}: refused, {folder / PROVENANCE}: {'.'.join(str(p) for p in first['loc'])}: {first['msg']}"
        ) from None
    if prov.name != name:
        raise UserError(f"{ref}: refused, its provenance names another agent ({prov.name!r})")
    checkpoint = folder / CHECKPOINT
    try:
        meta, blobs = read_verified(checkpoint)
    except CheckpointError as e:
        raise UserError(f"{ref}: refused, {e}") from None
    if meta["sha256"][MODEL] != prov.sha256:
        raise UserError(
            f"{ref}: refused, {checkpoint / MODEL} does not match the sha256 in its provenance (changed after it was shipped?)"
        )
    if int(meta["step"]) != prov.env_steps:
        raise UserError(
            f"{ref}: refused, its checkpoint is at step {meta['step']} but its provenance says {prov.env_steps} env steps"
        )
    try:
        config = Config.model_validate(stored_config(json.loads(blobs[CONFIG]))).model_dump(mode="json")
    except (ValueError, ValidationError) as e:
        why = (str(e).splitlines() or [type(e).__name__])[0]
        raise UserError(
            f"{ref}: refused, {checkpoint / CONFIG} is not a config this version reads ({why})"
        ) from None
    return prov, checkpoint, int(meta["step"]), config


def imported_provenance(row: dict[str, Any]) -> dict[str, Any] | None:
    """The provenance of the shipped agent a registry row was imported from (resolve_shipped), as
    JSON; None for a run trained in the registry."""
    return (row["summary"] or {}).get("shipped")


def resolve_shipped(store: RunStore, ref: str) -> str:
    """A run reference with `pretrained:NAME` replaced by that agent's run id in `store` (imported on first use)."""
    if not is_shipped(ref):
        return ref
    prov, checkpoint, step, config = read_shipped(ref)
    if store.path is None:
        raise UserError(f"{ref}: a shipped agent is imported into a registry file; allowed: --db PATH")
    summary = {
        "imported": f"{prov.name}:{prov.sha256}",
        "shipped": prov.model_dump(),
        "steps": step,
        **{f"val/{k}": v for k, v in prov.val.model_dump().items() if k != "episodes"},
        **({"codebook/usage": list(prov.codebook_usage)} if prov.codebook_usage is not None else {}),
    }
    db = store.path
    curve = [(s, CURVE_METRIC, v) for s, v in prov.curve]
    return store.import_pretrain(
        config,
        summary,
        step,
        lambda run: copy_checkpoint(checkpoint, checkpoint_dir(db, run), step),
        prov.commit,
        curve,
    )
