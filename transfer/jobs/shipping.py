"""`transfer ship`: a finished pretrain run's checkpoint, written as a shipped agent
(transfer.runs.shipped) that `pretrained:NAME` then names on any machine.

The model weights and the resolved config are kept bit for bit; the optimizer state is left out
(an adaptation starts its own optimizer), which keeps an agent at about 15 MB. The provenance is
read from the registry: the command rebuilt from the config, the commit the run was trained at,
its best-covered val evaluation at that step, and what `transfer plot` draws of the pretraining
(its train SR curve, thinned, and the val evaluation's code usage).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import secrets
import shlex
import shutil
from pathlib import Path
from typing import Any

from transfer.config import is_oracle, overrides_from_defaults, shipped_weights
from transfer.errors import UserError
from transfer.io import atomic_write_bytes
from transfer.report.collect import pretrain_label
from transfer.runs.checkpoints import load_checkpoint, save_checkpoint
from transfer.runs.folders import META, MODEL, to_json
from transfer.runs.refs import branch_lineage, source_checkpoint
from transfer.runs.shipped import (
    CHECKPOINT,
    CURVE_METRIC,
    CURVE_POINTS,
    NAME,
    PROVENANCE,
    Provenance,
    Stage,
    ValScores,
    imported_provenance,
    shipped_root,
)
from transfer.runs.store import RunStore


def val_eval(store: RunStore, run: str, step: int, domain: str) -> dict[str, Any]:
    """The run's val evaluation at `step` in its own domain with the most episodes (its row)."""
    evals = [
        r
        for r in store.list_runs("eval")
        if r["parent"] == run
        and r["status"] == "finished"
        and r["config"].get("checkpoint") == step
        and r["config"].get("split") == "val"
        and r["config"].get("domain") == domain
    ]
    if not evals:
        raise UserError(
            f"run {run} has no val evaluation in {domain} at step {step}; score it first: `transfer eval --run {run}:{step} --split val --episodes 200`"
        )
    return max(evals, key=lambda r: (r["config"]["episodes"], r["started"]))


def thin(points: list[tuple[int, float]], n: int) -> list[tuple[int, float]]:
    """At most `n` (>= 2) of `points`, evenly spaced by index, the first and the last always kept."""
    if n < 2:
        raise ValueError(f"thin keeps the first and the last point: n must be at least 2, got {n}")
    if len(points) <= n:
        return list(points)
    keep = sorted({round(i * (len(points) - 1) / (n - 1)) for i in range(n)})
    return [points[i] for i in keep]


def _command(chain: list[tuple[dict[str, Any], int | None]], i: int) -> str:
    """The command of stage `i` of `chain`: its config as --set flags, and the checkpoint of the
    stage before it as --branch; an imported shipped agent's own recorded command."""
    row = chain[i][0]
    if i == 0 and (shipped := imported_provenance(row)):
        return str(shipped["command"])
    sets = [a for kv in overrides_from_defaults(row["config"]) for a in ("--set", kv)]
    branch = ["--branch", f"{chain[i - 1][0]['id']}:{chain[i - 1][1]}"] if i > 0 else []
    return shlex.join(["transfer", "pretrain", *sets, *branch])


def _stages(chain: list[tuple[dict[str, Any], int | None]]) -> tuple[Stage, ...]:
    """The stages before the last run of `chain`, oldest first. A chain that starts at an imported
    shipped agent starts with that agent's own stages, and names it `pretrained:NAME` (its run id
    is this registry's alone)."""
    root = imported_provenance(chain[0][0])
    earlier = tuple(Stage.model_validate(s) for s in root.get("branched_from", ())) if root else ()
    return earlier + tuple(
        Stage(
            run=f"pretrained:{root['name']}" if i == 0 and root else r["id"],
            command=_command(chain, i),
            commit=r["code_version"],
            until_step=until,
        )
        for i, (r, until) in enumerate(chain)
        if until is not None
    )


def _swap_in(tmp: Path, final: Path, replace: bool, name: str) -> None:
    """Rename the finished `tmp` folder to `final`; an old `final` is moved aside first and removed
    only once the new one is in place (put back if the swap fails)."""
    old = final.parent / f".old-{name}-{secrets.token_hex(4)}" if final.exists() else None
    if old is not None:
        if not replace:
            raise UserError(f"--name {name}: {final} exists; pass --replace to overwrite it")
        os.rename(final, old)
    try:
        os.rename(tmp, final)  # fails if another ship made `final` meanwhile: nothing is overwritten
    except OSError:
        if old is not None and not final.exists():
            os.rename(old, final)
        raise UserError(
            f"--name {name}: {final} appeared while this agent was written; pass --replace to overwrite it"
        ) from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def ship_run(
    store: RunStore, ref: str, name: str, root: Path | None = None, replace: bool = False
) -> tuple[Provenance, Path]:
    """Write `ref`'s checkpoint as the shipped agent `name` under `root`; returns its provenance and folder."""
    if not NAME.fullmatch(name):
        raise UserError(
            f"--name {name!r}: allowed: lower-case letters, digits, '-' and '_', starting with a letter or digit (at most 40)"
        )
    root = shipped_root() if root is None else Path(root)
    final = root / name
    if final.exists() and not replace:
        raise UserError(f"--name {name}: {final} exists; pass --replace to overwrite it")
    row, ck_row = source_checkpoint(store, ref, "--run")
    config: dict[str, Any] = row["config"]
    if is_oracle(config):
        raise UserError(
            f"run {row['id']} was trained on privileged perception (backbone {config['model']['backbone']}); only agents that see frames ship"
        )
    if not shipped_weights(config["model"]):
        raise UserError(
            f"run {row['id']} loads its backbone from {config['model']['backbone_weights']}, a file that does not ship; "
            f"allowed: the default weights, or a sem_cnn or seg_cnn file named transfer/weights/NAME.safetensors"
        )
    ck = load_checkpoint(ck_row["path"])
    scored = val_eval(store, row["id"], ck.step, config["domain"]["name"])
    val = ValScores(
        success_rate=scored["summary"]["success_rate"],
        spl=scored["summary"]["spl"],
        episodes=scored["config"]["episodes"],
    )
    chain = branch_lineage(store, row["id"])
    # The whole curve of a branched run: each earlier stage's up to where the next began.
    curve = [
        (m["step"], m["value"])
        for stage, until in chain
        for m in store.metrics(stage["id"], CURVE_METRIC)
        if m["step"] <= (ck.step if until is None else until) and math.isfinite(m["value"])
    ]
    usage = scored["summary"].get("codebook/usage")
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".tmp-{name}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        written = save_checkpoint(
            tmp, ck.step, ck.model_state, {}, ck.config, {"shipped": name, "source_run": row["id"]}
        )
        os.rename(written, tmp / CHECKPOINT)
        meta = json.loads((tmp / CHECKPOINT / META).read_text())  # save_checkpoint hashed what it wrote
        prov = Provenance(
            name=name,
            # The lineage's lr, not only the last stage's: a branch that lowered PPO's lr at 1M
            # reads as the one run with that lr schedule would.
            model=pretrain_label(store, row["id"]),
            command=_command(chain, len(chain) - 1),
            commit=row["code_version"],
            env_steps=ck.step,
            val=val,
            sha256=meta["sha256"][MODEL],
            source_run=row["id"],
            made=datetime.date.today().isoformat(),
            curve=tuple(thin(curve, CURVE_POINTS)),
            codebook_usage=None if usage is None else tuple(float(u) for u in usage),
            branched_from=_stages(chain),
        )
        atomic_write_bytes(tmp / PROVENANCE, (to_json(prov.model_dump(), indent=1) + "\n").encode())
        _swap_in(tmp, final, replace, name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return prov, final
