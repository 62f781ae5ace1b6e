"""`transfer pack --sweep` / `transfer unpack`: an adaptation sweep carried to another registry, on
another machine, so that an experiment longer than one machine's life goes on where it stopped.

A sweep pack is a folder with `pack.json`: the sweep's row, its trials, and the registry rows
behind them -- the source run, each finished trial's adapt run with its metrics and checkpoint
rows, and the evaluations of both (val, test, zero-shot, and any checkpoint scored since, such as
an adaptation curve) with their episodes. That is everything `transfer export`, `transfer plot`
and `probes/val_curve.py --scored-only` read, so a finished sweep travels as rows alone.

Checkpoint files travel only where work is left that needs them:
- the source's, unless it is an imported shipped agent (`pretrained:NAME`): the registry
  elsewhere copies that one from its own shipped agents, checked against the same sha256;
- for a sweep not finished yet, the last checkpoint of each finished trial that has no test score:
  the finaliser scores the chosen lr's trials from them.
A trial that was pending, running or crashed travels as pending, and the same `transfer sweep`
command runs it again there; a finished trial is never run again.

Torch-free, like the registry: a pack is copied and checked, never loaded.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from sqlite_utils import Database

from transfer.errors import UserError
from transfer.runs import sweeps
from transfer.runs.folders import (
    CheckpointError,
    checkpoint_dir,
    copy_checkpoint,
    is_complete,
    read_verified,
    to_json,
)
from transfer.runs.packs import PACK, read_doc, same_run, stored_row, write_pack
from transfer.runs.refs import branch_lineage, choose_checkpoint, split_ref
from transfer.runs.shipped import PREFIX, read_shipped
from transfer.runs.store import RunStore

KIND = "sweep"
FORMAT = 1
SOURCE, TRIALS = "source", "trials"  # checkpoint folders inside the pack
# A trial that did not finish travels as a fresh pending one: these columns start again there.
RESET = {
    "status": "pending",
    **dict.fromkeys(
        ("run", "val_eval", "test_eval", "pid", "host", "started", "ended", "val_sr", "val_spl", "error")
    ),
}


def _columns(store: RunStore, table: str) -> list[str]:
    return list(store.db[table].columns_dict)


def _select(store: RunStore, table: str, column: str, ids: list[str]) -> list[dict[str, Any]]:
    if not ids:
        return []
    cols = _columns(store, table)
    marks = ", ".join("?" * len(ids))
    cur = store.db.execute(f"SELECT {', '.join(cols)} FROM {table} WHERE {column} IN ({marks})", ids)
    return [dict(zip(cols, r)) for r in cur.fetchall()]


def sweep_rows(store: RunStore, sweep: str, only: set[tuple[float, int]] | None = None) -> dict[str, Any]:
    """The pack document of `sweep` (without checkpoint files): its rows and the rows behind them.
    A sweep with a trial still running is refused: packed as pending, it would run twice.

    `only`: the (lr, seed) trials to carry, the others left out with everything behind them (a
    cluster backend's pieces: the source alone for a worker, `set()`, and one trial back)."""
    sweeps.sweep_row(store, sweep)  # a one-line error naming the sweeps there are
    sweeps.mark_dead(store, sweep)  # a trial whose worker died here is crashed, not running
    (row,) = _select(store, "sweeps", "id", [sweep])
    config = json.loads(row["config"])
    source, step_text = split_ref(config["source"])
    found = [t for t in sweeps.trials(store, sweep) if only is None or (t["lr"], t["seed"]) in only]
    running = [t for t in found if t["status"] == "running"]
    if running:
        t = running[0]
        raise UserError(
            f"sweep {sweep}: {len(running)} trial(s) still running (lr {t['lr']:g} seed {t['seed']}: pid {t['pid']} on {t['host']}); "
            "allowed: a sweep none of whose trials runs (stop its workers, or pack it when they are done)"
        )
    trials = [t if t["status"] == "finished" else {**t, **RESET} for t in found]
    adapt_runs = [t["run"] for t in trials if t["status"] == "finished"]
    # The source checkpoint the trials adapted from (each adapt run records it); with none
    # finished yet, the one the sweep's reference names now.
    steps = {int(store.get(r)["config"]["adapt"]["checkpoint"]) for r in adapt_runs}
    if len(steps) > 1:
        raise UserError(
            f"sweep {sweep}: its trials adapted from source steps {sorted(steps)}; allowed: a sweep of one source checkpoint"
        )
    source_ck = choose_checkpoint(
        store, source, str(steps.pop()) if steps else step_text, f"sweep {sweep}'s source {config['source']}"
    )
    # The source and the runs it was branched from, with their metrics up to where the next
    # began: a branched source keeps its label there (collect.pretrain_label reads the lineage's
    # lr) and its pretraining curve.
    chain = branch_lineage(store, source)
    lineage = [r["id"] for r, _ in chain]
    lineage_metrics = [
        [m["run"], m["step"], m["name"], m["value"]]
        for r, until in chain
        for m in _select(store, "metrics", "run", [r["id"]])
        if until is None or m["step"] <= until
    ]
    source_row = store.get(source)
    summary = json.loads(row["summary"] or "{}")
    # The source's evaluations this sweep reads: its zero-shot test scores, its scores in the
    # target domain (an adaptation curve's step 0) and the val score its pretraining plot reads
    # code usage from. The trials' evaluations: all of them.
    named = {*summary.get("zero_shot", {}).values(), (source_row["summary"] or {}).get("val_eval")} - {None}
    evals = [
        r["id"]
        for r in store.list_runs("eval")
        if r["status"] == "finished"
        and (
            r["parent"] in adapt_runs
            or (r["parent"] == source and (r["id"] in named or r["config"].get("domain") == config["domain"]))
        )
    ]
    runs = {r["id"]: r for r in _select(store, "runs", "id", [*lineage, *adapt_runs, *evals])}
    root = runs[lineage[0]]
    root["parent"], root["parent_step"] = None, None  # the pack carries no run before the lineage
    for (_, began), (r, _) in zip(chain, chain[1:]):
        # Recorded, not inferred: the registry elsewhere lacks the checkpoints that branch_lineage
        # would infer an old branch's start from.
        runs[r["id"]]["parent_step"] = began
    order = {run: i for i, run in enumerate(lineage)}
    return {
        "format": FORMAT,
        "kind": KIND,
        "sweep": {
            **row,
            "finalizer": None,
            "finalizer_host": None,
            "status": "finished" if row["status"] == "finished" else "running",
        },
        "trials": trials,
        # Parents first: the lineage oldest first, then the adapt runs, then the evaluations.
        "runs": sorted(
            runs.values(),
            key=lambda r: (order.get(r["id"], len(order)), r["kind"] == "eval", r["started"], r["id"]),
        ),
        "metrics": lineage_metrics
        + [
            [m["run"], m["step"], m["name"], m["value"]] for m in _select(store, "metrics", "run", adapt_runs)
        ],
        "episodes": _select(store, "episodes", "run", evals),
        "checkpoints": [
            {k: v for k, v in c.items() if k != "path"}
            for c in _select(store, "checkpoints", "run", adapt_runs)
        ],
        "source": {
            "run": source,
            "step": int(source_ck["step"]),
            "imported": (source_row["summary"] or {}).get("imported"),
            "path": source_ck["path"],
        },
    }


def pack_sweep(
    store: RunStore,
    sweep: str,
    out: Path,
    only: set[tuple[float, int]] | None = None,
    carry_source: bool = True,
) -> tuple[str, int, int, Path]:
    """Write `sweep` (finished or not) as the pack folder `out`; returns (sweep, finished trials,
    checkpoints carried, folder). Nothing is left at `out` if it fails. `only`: as sweep_rows's;
    `carry_source=False` leaves the source's checkpoint out (a trial going back to a registry
    that has it)."""
    out = Path(out)
    if out.exists():
        raise UserError(f"--out {out}: exists; allowed: a path that does not exist yet")
    doc = sweep_rows(store, sweep, only)
    carry: dict[str, Path] = {}
    source_path = Path(doc["source"].pop("path"))  # where it lies here says nothing elsewhere
    # a shipped source ships there too: only others travel
    if carry_source and doc["source"]["imported"] is None:
        if not is_complete(source_path):
            raise UserError(
                f"sweep {sweep}: its source checkpoint {source_path} is missing or fails its sha256 check; allowed: a sweep whose source is intact"
            )
        carry[SOURCE] = source_path
    if doc["sweep"]["status"] != "finished":
        for t in doc["trials"]:
            if t["status"] == "finished" and t["test_eval"] is None:
                last = store.latest_checkpoint(t["run"])
                if last is None:
                    raise UserError(
                        f"sweep {sweep}: trial lr {t['lr']:g} seed {t['seed']} (run {t['run']}) has no checkpoint left to carry"
                    )
                carry[f"{TRIALS}/{t['run']}"] = Path(last["path"])
    write_pack(out, doc, carry)
    return sweep, sum(t["status"] == "finished" for t in doc["trials"]), len(carry), out


def is_sweep_pack(folder: Path) -> bool:
    """Whether `folder/pack.json` says it is a sweep pack (a run pack says nothing of its kind)."""
    try:
        return json.loads((Path(folder) / PACK).read_text()).get("kind") == KIND
    except (OSError, ValueError, AttributeError):
        return False


def read_sweep_pack(folder: Path) -> dict[str, Any]:
    """pack.json of a sweep pack, its carried checkpoints' hashes checked; else a one-line UserError."""
    folder = Path(folder)

    def parse(doc: dict[str, Any]) -> list[dict[str, Any]]:
        sweep, trials, runs, source = doc["sweep"], doc["trials"], doc["runs"], doc["source"]
        ids = {r["id"] for r in runs}
        finished = [t for t in trials if t["status"] == "finished"]
        bad = [
            t
            for t in finished
            if t["run"] not in ids
            or t["val_eval"] not in ids
            or (t["test_eval"] is not None and t["test_eval"] not in ids)
        ]
        if source["run"] not in ids or bad or any(t["sweep"] != sweep["id"] for t in trials):
            raise ValueError("its trials or source name runs it does not carry")
        int(source["step"])
        if not (source["imported"] is None or isinstance(source["imported"], str)):
            raise TypeError("source.imported must be null or NAME:SHA256")
        if not all(isinstance(doc[k], list) for k in ("metrics", "episodes", "checkpoints")):
            raise TypeError("metrics, episodes and checkpoints must be lists")
        return finished

    doc, finished = read_doc(folder, FORMAT, parse)
    for sub in [SOURCE, *(f"{TRIALS}/{t['run']}" for t in finished)]:
        if (folder / sub).exists():
            try:
                meta, _ = read_verified(folder / sub)
            except CheckpointError as e:
                raise UserError(f"{folder}: refused, {e}") from None
            if sub == SOURCE and int(meta["step"]) != int(doc["source"]["step"]):
                raise UserError(
                    f"{folder}: refused, its source checkpoint is at step {meta['step']} but pack.json says {doc['source']['step']}"
                )
    return doc


def _shipped_source(doc: dict[str, Any]) -> Path:
    """The shipped agent's checkpoint folder that the pack's imported source came from."""
    key = doc["source"]["imported"]
    name, _, sha = key.partition(":")
    prov, checkpoint, step, _ = read_shipped(PREFIX + name)
    if prov.sha256 != sha or step != doc["source"]["step"]:
        raise UserError(
            f"the pack's source is {PREFIX}{name} with weights sha256 {sha[:12]}, but the shipped {PREFIX}{name} has {prov.sha256[:12]}; "
            "allowed: TRANSFER_PRETRAINED set to a folder holding the agent the sweep was run from"
        )
    return checkpoint


def unpack_sweep(store: RunStore, folder: Path) -> tuple[str, int, bool]:
    """Import the sweep pack `folder` into the registry `store`; returns (sweep, finished trials,
    whether anything was written). The same pack again changes nothing; a registry that holds the
    sweep with other finished trials, or other runs under the pack's ids, is refused."""
    folder = Path(folder)
    doc = read_sweep_pack(folder)
    if store.path is None:
        raise UserError("a pack is unpacked into a registry file; allowed: --db PATH")
    sweep = doc["sweep"]["id"]
    finished = {(t["lr"], t["seed"]): t["run"] for t in doc["trials"] if t["status"] == "finished"}
    held = _select(store, "sweeps", "id", [sweep])
    if held:
        ours = {
            (t["lr"], t["seed"]): t["run"] for t in sweeps.trials(store, sweep) if t["status"] == "finished"
        }
        if held[0]["key"] == doc["sweep"]["key"] and all(ours.get(k) == run for k, run in finished.items()):
            return sweep, len(ours), False  # this pack (or a later one of the sweep), imported before
        raise UserError(
            f"--db {store.path}: already holds sweep {sweep} with other finished trials; allowed: a registry without it (or the same pack again)"
        )
    present = present_runs(store, doc)
    source, step, imported = doc["source"]["run"], int(doc["source"]["step"]), doc["source"]["imported"]
    copies: dict[str, tuple[Path, int]] = {}  # run -> (checkpoint folder to copy in, step)
    if source not in present:
        if imported is not None:
            # Another import of the same agent would be what `pretrained:NAME` resolves to here,
            # and the sweep (keyed by the source's id) would not be found again.
            other = store.imported_run(imported)
            if other:
                raise UserError(
                    f"--db {store.path}: holds {PREFIX}{imported.partition(':')[0]} as run {other}, the pack as run {source}; "
                    "allowed: a registry that has not imported it yet (unpack sweep packs into a new registry first)"
                )
            copies[source] = (_shipped_source(doc), step)
        elif (folder / SOURCE).exists():
            copies[source] = (folder / SOURCE, step)
        else:
            raise UserError(
                f"{folder}: refused, its source run {source} carries no checkpoint ({SOURCE}/ is missing)"
            )
    for t in doc["trials"]:
        if t["status"] == "finished" and t["run"] not in present and (folder / TRIALS / t["run"]).exists():
            meta, _ = read_verified(folder / TRIALS / t["run"])
            copies[t["run"]] = (folder / TRIALS / t["run"], int(meta["step"]))
    new = {r["id"] for r in doc["runs"] if r["id"] not in present}
    made: list[Path] = []
    try:
        # One write transaction: rows and copied checkpoints land together or not at all.
        with store.write() as w:
            write_rows(w, store, doc, new, copies, made)
            w["sweeps"].insert(keep(store, doc["sweep"], "sweeps"))
            w["trials"].insert_all(keep_all(store, doc["trials"], "trials"))
    except BaseException:
        for path in made:
            shutil.rmtree(path, ignore_errors=True)
        raise
    return sweep, len(finished), True


def keep_all(store: RunStore, rows: list[dict[str, Any]], table: str) -> list[dict[str, Any]]:
    """`rows` without the columns `table` lacks here (a pack from a newer registry may carry more);
    the schema read once (sqlite-utils queries it on every `columns_dict`)."""
    columns = store.db[table].columns_dict
    return [{k: v for k, v in row.items() if k in columns} for row in rows]


def keep(store: RunStore, row: dict[str, Any], table: str) -> dict[str, Any]:
    """keep_all() of one row."""
    return keep_all(store, [row], table)[0]


def write_rows(
    w: Database,
    store: RunStore,
    doc: dict[str, Any],
    new: set[str],
    copies: dict[str, tuple[Path, int]],
    made: list[Path],
) -> None:
    """Inside the caller's write transaction: the pack's rows of the runs in `new` (runs, metrics,
    episodes, checkpoint rows pointing into this registry's folders) and each checkpoint in
    `copies` (run -> (folder, step)) copied in and checked. Each folder made is appended to `made`
    as it is made, for the caller to remove if its transaction fails."""
    source = doc["source"]["run"]
    if store.path is None:
        raise UserError("a pack is unpacked into a registry file; allowed: --db PATH")
    for r in doc["runs"]:
        if r["id"] in new:
            w["runs"].insert(keep(store, stored_row(r), "runs"))
    w["metrics"].insert_all(
        [{"run": r, "step": int(s), "name": n, "value": v} for r, s, n, v in doc["metrics"] if r in new],
        replace=True,
    )
    w["episodes"].insert_all(
        keep_all(store, [e for e in doc["episodes"] if e["run"] in new], "episodes"), replace=True
    )
    for c in keep_all(store, [c for c in doc["checkpoints"] if c["run"] in new], "checkpoints"):
        path = checkpoint_dir(store.path, c["run"]) / f"step-{int(c['step']):012d}"
        w["checkpoints"].insert({**c, "path": str(path)}, replace=True)
    for run, (src, at) in copies.items():
        final = checkpoint_dir(store.path, run) / f"step-{at:012d}"
        if final.exists():
            raise UserError(
                f"{final} exists but the registry does not list it (an unpack killed midway?); allowed: remove that folder, then unpack again"
            )
        copied = copy_checkpoint(src, final.parent, at)
        made.append(copied)
        read_verified(copied)  # the copy is what was packed, or nothing is committed
        if run == source:  # a trial's row came with the pack, naming this same folder
            w["checkpoints"].insert(
                {"run": run, "step": at, "path": str(copied), "metrics": to_json({}), "created": time.time()},
                replace=True,
            )


def present_runs(store: RunStore, doc: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The pack's runs this registry holds already, by id; UserError if one of them is another run."""
    present = {r["id"]: r for r in _select(store, "runs", "id", [r["id"] for r in doc["runs"]])}
    for theirs in doc["runs"]:
        mine = present.get(theirs["id"])
        if mine is not None and not same_run(mine, theirs):
            raise UserError(
                f"--db {store.path}: holds another run {theirs['id']} (its config, commit or start differ from the pack's); allowed: a registry without it"
            )
    return present
