"""`transfer pack` / `transfer unpack`: one pretrain run carried to another registry, on another
machine, with everything needed to go on training it there (`transfer resume`, `pretrain --branch`).

A pack is a folder: `checkpoint/`, one checkpoint folder of the run exactly as training wrote it
(weights, optimiser, step counters and sampling RNG, each file hashed in its meta.json), and
`pack.json`: the registry rows of the run and of the runs it was branched from, with their metrics
up to where the pack (or the next stage) begins. The run keeps its id, so its lineage, its
commands in a later `transfer ship` and the curves read the same in the new registry. A shipped
agent (transfer.runs.shipped) leaves the optimiser state out to stay small; a pack keeps it, so
a run that outlives one machine (a session, a lease) goes on with the same Adam moments.

Torch-free, like the registry: a pack is copied and checked, never loaded.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from transfer.config import stored_config
from transfer.errors import UserError
from transfer.io import atomic_write_bytes
from transfer.runs.folders import CheckpointError, checkpoint_dir, copy_checkpoint, read_verified, to_json
from transfer.runs.refs import branch_lineage, choose_checkpoint, split_ref
from transfer.runs.store import RunStore

PACK, CHECKPOINT = "pack.json", "checkpoint"
FORMAT = 1
# What identifies a run across registries: a row with the same id and these is the same run.
IDENTITY = ("kind", "config", "code_version", "started", "seed")
T = TypeVar("T")


def pack_rows(store: RunStore, run: str, step: int) -> tuple[list[dict[str, Any]], list[list[Any]]]:
    """The rows of `run` and of the runs it was branched from (oldest first), and their metric rows
    (run, step, name, value), each stage's up to the step the next began from, `run`'s up to `step`.
    A run still `running` is packed as `crashed`: elsewhere it can only be resumed."""
    chain = branch_lineage(store, run)
    rows: list[dict[str, Any]] = []
    metrics: list[list[Any]] = []
    for i, (row, until) in enumerate(chain):
        row = dict(row)
        if i == 0:
            row["parent"], row["parent_step"] = None, None  # a parent the pack does not carry
        else:
            # Recorded, not inferred: the registry elsewhere lacks the parent's checkpoints that
            # branch_lineage would infer an old branch's start from.
            row["parent_step"] = chain[i - 1][1]
        if row["status"] == "running":
            row["status"] = "crashed"
        end = step if until is None else until
        if until is None and row["status"] == "finished" and (row["summary"] or {}).get("steps") != step:
            row["status"] = "crashed"  # packed short of its end: resumable from the pack's checkpoint
        if row["summary"]:
            # Evaluations stay behind: no carried summary may name one the registry elsewhere lacks.
            row["summary"] = {
                k: v for k, v in row["summary"].items() if k != "val_eval" and not k.startswith("val/")
            }
        rows.append(row)
        metrics += [
            [row["id"], m["step"], m["name"], m["value"]]
            for m in store.metrics(row["id"])
            if m["step"] <= end
        ]
    return rows, metrics


def pack_run(store: RunStore, ref: str, out: Path) -> tuple[str, int, Path]:
    """Write run `ref` (RUN or RUN:STEP, a pretrain run of any status) as the pack folder `out`;
    returns (run, step, folder). Nothing is left at `out` if it fails."""
    out = Path(out)
    if out.exists():
        raise UserError(f"--out {out}: exists; allowed: a path that does not exist yet")
    run, step = split_ref(ref)
    row = store.get(run)
    if row["kind"] != "pretrain":
        article = "an" if row["kind"][0] in "aeiou" else "a"
        raise UserError(
            f"--run {ref}: {article} {row['kind']} run; allowed: a pretrain run (see `transfer runs --kind pretrain`)"
        )
    chosen = choose_checkpoint(store, run, step, f"--run {ref}")
    rows, metrics = pack_rows(store, run, int(chosen["step"]))
    doc = {"format": FORMAT, "run": run, "step": int(chosen["step"]), "runs": rows, "metrics": metrics}
    write_pack(out, doc, {CHECKPOINT: Path(chosen["path"])})
    return run, int(chosen["step"]), out


def write_pack(out: Path, doc: dict[str, Any], checkpoints: dict[str, Path]) -> Path:
    """The pack folder `out`: `doc` as pack.json and each checkpoint folder copied to its name
    inside, each copy checked against its hashes; written aside and renamed in, so nothing is
    left at `out` if it fails."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".tmp-{out.name}-{secrets.token_hex(4)}"
    try:
        tmp.mkdir()
        for name, path in checkpoints.items():
            shutil.copytree(path, tmp / name)
            read_verified(tmp / name)  # what was copied is what training wrote
        atomic_write_bytes(tmp / PACK, (to_json(doc, indent=1) + "\n").encode())
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def read_doc(folder: Path, fmt: int, parse: Callable[[dict[str, Any]], T]) -> tuple[dict[str, Any], T]:
    """`folder`'s pack.json and what `parse` reads of it (a ValueError, KeyError or TypeError there
    means malformed); a missing, malformed or other-format file is a one-line UserError."""
    try:
        doc = json.loads((folder / PACK).read_text())
        parsed = parse(doc)
    except OSError:
        raise UserError(
            f"{folder}: not a pack, {folder / PACK} is missing (write one with `transfer pack`)"
        ) from None
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"{folder / PACK}: malformed ({type(e).__name__}: {e})") from None
    if doc.get("format") != fmt:
        raise UserError(f"{folder / PACK}: format {doc.get('format')!r}; allowed: {fmt}")
    return doc, parsed


def read_pack(folder: Path) -> dict[str, Any]:
    """pack.json of `folder`, its checkpoint's hashes and step checked; else a one-line UserError."""
    folder = Path(folder)
    doc, (runs, metrics, run, step) = read_doc(
        folder, FORMAT, lambda d: (d["runs"], d["metrics"], str(d["run"]), int(d["step"]))
    )
    if not runs or runs[-1].get("id") != run or any(r.get("kind") != "pretrain" for r in runs):
        raise UserError(f"{folder / PACK}: its runs must be pretrain runs ending with {run}")
    try:
        meta, _ = read_verified(folder / CHECKPOINT)
    except CheckpointError as e:
        raise UserError(f"{folder}: refused, {e}") from None
    if int(meta["step"]) != step:
        raise UserError(
            f"{folder}: refused, its checkpoint is at step {meta['step']} but pack.json says {step}"
        )
    return {"run": run, "step": step, "runs": runs, "metrics": metrics}


def stored_row(row: dict[str, Any]) -> dict[str, Any]:
    """A run row from a pack, its config as a registry of this version holds it (a pack written before a
    config key existed says what its runs trained with: transfer.config.legacy); text stays text."""
    cfg = row.get("config")
    if cfg is None:
        return row
    new = stored_config(json.loads(cfg) if isinstance(cfg, str) else cfg)
    return {**row, "config": to_json(new) if isinstance(cfg, str) else new}


def same_run(mine: dict[str, Any], theirs: dict[str, Any]) -> bool:
    """Whether two registry rows (config parsed or as stored) are one run: IDENTITY agrees."""

    def value(row: dict[str, Any], k: str) -> Any:
        v = row.get(k)
        if k != "config" or v is None:
            return v
        # parsed (key order cannot tell two equal configs apart), and read as the registry reads it
        return stored_config(json.loads(v) if isinstance(v, str) else v)

    return all(value(mine, k) == value(theirs, k) for k in IDENTITY)


def unpack(store: RunStore, folder: Path) -> tuple[str, int]:
    """Import the pack `folder` into the registry `store`: its runs under their own ids, their metrics,
    and its checkpoint copied into the registry's folder. Returns (run, step). Importing the same
    pack again changes nothing; a registry holding another run under one of its ids is refused."""
    pack = read_pack(folder)
    run, step = pack["run"], pack["step"]
    if store.path is None:
        raise UserError("a pack is unpacked into a registry file; allowed: --db PATH")
    ids = {p["id"] for p in pack["runs"]}
    present = {r["id"]: r for r in store.list_runs() if r["id"] in ids}
    for theirs in pack["runs"]:
        mine = present.get(theirs["id"])
        if mine is not None and not same_run(mine, theirs):
            raise UserError(
                f"--db {store.path}: holds another run {theirs['id']} (its config, commit or start differ from the pack's); allowed: a registry without it"
            )
    if run in present:
        if step in {c["step"] for c in store.checkpoints(run)}:
            return run, step  # this pack, imported before
        # The run went on here, or another pack of it came in: two histories must not mix.
        raise UserError(
            f"--db {store.path}: already holds run {run} at other steps; allowed: a registry without it (or the same pack again)"
        )
    final = checkpoint_dir(store.path, run) / f"step-{step:012d}"
    if final.exists():
        raise UserError(
            f"{final} exists but the registry does not list it (an unpack killed midway?); allowed: remove that folder, then unpack again"
        )
    columns = set(store.db["runs"].columns_dict)
    copied: Path | None = None
    try:
        # One write transaction: rows, metrics and the checkpoint's row land together or not at all.
        with store.write() as w:
            for theirs in map(stored_row, pack["runs"]):
                if theirs["id"] not in present:
                    w["runs"].insert(
                        {
                            k: (to_json(v) if k in ("config", "summary") and v is not None else v)
                            for k, v in theirs.items()
                            if k in columns
                        }
                    )
            w["metrics"].insert_all(
                [
                    {"run": r, "step": int(s), "name": n, "value": None if v is None else float(v)}
                    for r, s, n, v in pack["metrics"]
                ],
                replace=True,
            )
            copied = copy_checkpoint(Path(folder) / CHECKPOINT, final.parent, step)
            read_verified(copied)  # the copy is what was packed, or nothing is committed
            w["checkpoints"].insert(
                {
                    "run": run,
                    "step": step,
                    "path": str(copied.resolve()),
                    "metrics": to_json({}),
                    "created": time.time(),
                },
                replace=True,
            )
    except BaseException:
        if copied is not None:
            shutil.rmtree(copied, ignore_errors=True)
        raise
    return run, step
