"""`transfer ship`: a finished pretrain run's checkpoint, written as a shipped agent
(transfer.runs.shipped) that `pretrained:NAME` then names on any machine.

The model weights and the resolved config are kept bit for bit; the optimizer state is left out
(an adaptation starts its own optimizer), which keeps an agent at about 15 MB. The provenance is
read from the registry: the command rebuilt from the config, the commit the run was trained at,
and its best-covered val evaluation at that step.
"""

from __future__ import annotations

import datetime
import os
import secrets
import shlex
import shutil
from pathlib import Path
from typing import Any

from transfer.config import is_oracle, overrides_from_defaults, paper_name
from transfer.errors import UserError
from transfer.runs.checkpoints import load_checkpoint, save_checkpoint
from transfer.runs.folders import MODEL, read_verified, to_json
from transfer.runs.refs import source_checkpoint
from transfer.runs.shipped import CHECKPOINT, NAME, PROVENANCE, Provenance, shipped_root
from transfer.runs.store import RunStore


def val_scores(store: RunStore, run: str, step: int) -> dict[str, float]:
    """The run's val evaluation at `step` with the most episodes: success_rate, spl, episodes."""
    evals = [
        r
        for r in store.list_runs("eval")
        if r["parent"] == run and r["status"] == "finished" and r["config"].get("checkpoint") == step and r["config"].get("split") == "val"
    ]
    if not evals:
        raise UserError(f"run {run} has no val evaluation at step {step}; score it first: `transfer eval --run {run}:{step} --split val --episodes 200`")
    best = max(evals, key=lambda r: (r["config"]["episodes"], r["started"]))
    return {"success_rate": float(best["summary"]["success_rate"]), "spl": float(best["summary"]["spl"]), "episodes": float(best["config"]["episodes"])}


def ship_run(db: Path, ref: str, name: str, root: Path | None = None, replace: bool = False) -> tuple[Provenance, Path]:
    """Write `ref`'s checkpoint as the shipped agent `name` under `root`; returns its provenance and folder."""
    if not NAME.fullmatch(name):
        raise UserError(f"--name {name!r}: allowed: lower-case letters, digits, '-' and '_', starting with a letter or digit (at most 40)")
    root = shipped_root() if root is None else Path(root)
    final = root / name
    if final.exists() and not replace:
        raise UserError(f"--name {name}: {final} exists; pass --replace to overwrite it")
    store = RunStore.open(db)
    row, ck_row = source_checkpoint(store, ref)
    config: dict[str, Any] = row["config"]
    if is_oracle(config):
        raise UserError(f"run {row['id']} was trained on privileged perception (backbone {config['model']['backbone']}); only agents that see frames ship")
    if config["model"].get("backbone_weights") is not None:
        raise UserError(
            f"run {row['id']} loads its backbone from {config['model']['backbone_weights']}, a file that does not ship; allowed: the default weights"
        )
    ck = load_checkpoint(ck_row["path"])
    prov = Provenance(
        name=name,
        model=paper_name(config["model"]["bottleneck"]),
        command=shlex.join(["transfer", "pretrain", *[a for kv in overrides_from_defaults(config) for a in ("--set", kv)]]),
        commit=row["code_version"],
        env_steps=ck.step,
        val=val_scores(store, row["id"], ck.step),
        sha256="",
        source_run=row["id"],
        made=datetime.date.today().isoformat(),
    )
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".tmp-{name}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        written = save_checkpoint(tmp, ck.step, ck.model_state, {}, ck.config, {"shipped": name, "source_run": row["id"]})
        os.rename(written, tmp / CHECKPOINT)
        meta, _ = read_verified(tmp / CHECKPOINT)
        prov = prov.model_copy(update={"sha256": meta["sha256"][MODEL]})
        (tmp / PROVENANCE).write_text(to_json(prov.model_dump(), indent=1) + "\n")
        if final.exists():
            old = root / f".old-{name}-{secrets.token_hex(4)}"
            os.rename(final, old)
            shutil.rmtree(old)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return prov, final
