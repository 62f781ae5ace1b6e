"""`transfer curve`: val SR and SPL against env steps, each checkpoint of a run scored on the val manifest.

The paper's convergence claim is about this curve. Each checkpoint is scored with `transfer eval`'s
own code (`record_eval`: manifest episodes 0..N-1, recorded as an eval run in the registry), and a
checkpoint already scored on as many episodes is read back, not played again. An adaptation's curve
starts at step 0 with its source played zero-shot in the target domain; `follow` draws a run and the
runs it branched from as one curve. The figure is `transfer.report.curves`'.
"""

from __future__ import annotations

from transfer.config import paper_name
from transfer.errors import UserError
from transfer.jobs.evaluation import load_run_policy, record_eval
from transfer.report.collect import adapted_label, model_name
from transfer.runs.folders import is_complete
from transfer.runs.refs import branch_lineage, run_of
from transfer.runs.store import RunStore


def scored(store: RunStore, episodes: int) -> dict[tuple[str, int, str], dict]:
    """(run, step, domain) -> the summary of its first finished val eval on `episodes` episodes: read
    once a curve, not once a checkpoint (each read parses every eval run of the registry)."""
    found: dict[tuple[str, int, str], dict] = {}
    for row in store.list_runs("eval"):
        c = row["config"]
        if row["status"] == "finished" and c["split"] == "val" and c["episodes"] == episodes:
            found.setdefault((c["run"], c["checkpoint"], c["domain"]), row["summary"])
    return found


def lineage(store: RunStore, run: str) -> list[tuple[str, int]]:
    """(run, step) of each checkpoint of `run` and of the pretrain runs it branched from, oldest
    first: an ancestor's up to the one its child began from."""
    return [
        (row["id"], ck["step"])
        for row, began in branch_lineage(store, run)
        for ck in store.checkpoints(row["id"])
        if began is None or ck["step"] <= began
    ]


def curve(
    store: RunStore, run: str, episodes: int, every: int = 1, follow: bool = False, scored_only: bool = False
) -> dict:
    """Val SR and SPL at every `every`-th checkpoint of `run` (and, with `follow`, of the runs it
    branched from); `scored_only` plays no episode and keeps only checkpoints already scored. An
    adaptation's curve starts at step 0 with its source played zero-shot in the target domain."""
    row = store.get(run)
    if row["kind"] not in ("pretrain", "adapt"):
        raise UserError(
            f"run {run} is a {row['kind']} run; allowed: pretrain or adapt runs (see `transfer runs`)"
        )
    domain = row["config"]["domain"]["name"]
    checkpoints = lineage(store, run) if follow else [(run, ck["step"]) for ck in store.checkpoints(run)]
    # (owner, checkpoint step, where it is drawn): the checkpoints of the run's own domain.
    wanted = [(owner, step, step) for owner, step in checkpoints[every - 1 :: every]]
    adapt = row["config"].get("adapt")
    if adapt:
        wanted.insert(0, (run_of(adapt["source"]), int(adapt["checkpoint"]), 0))
    done = scored(store, episodes)
    paths = {
        (owner, ck["step"]): ck["path"]
        for owner in dict.fromkeys(o for o, _, _ in wanted)
        for ck in store.checkpoints(owner)
    }
    points, missing = [], []
    for owner, step, x in wanted:
        summary = done.get((owner, step, domain))
        if summary is None and scored_only:
            continue
        if summary is None and not ((path := paths.get((owner, step))) and is_complete(path)):
            # A checkpoint that stayed behind when its run was carried here (`transfer pack --sweep`
            # of an unfinished sweep carries only each trial's last one): no point, and said so.
            missing.append({"run": owner, "step": step})
            continue
        if summary is None:
            policy, cfg, step = load_run_policy(store, owner, str(step))
            _, summary = record_eval(
                store, owner, step, policy, domain, "val", episodes, cfg.domain.resolution
            )
        points.append(
            {
                "step": x,
                "run": owner,
                "checkpoint": step,
                "success_rate": summary["success_rate"],
                "spl": summary["spl"],
            }
        )
    stages = list(dict.fromkeys(owner for owner, _ in checkpoints)) or [run]
    what = f"{domain} {'adaptation' if adapt else 'pretraining'}"
    # An adaptation is named as tables name it: its source's label, then what it fine-tuned.
    model, part = model_name(store, run), adapted_label(row["config"]) if adapt else "pretraining"
    label = f"{model}, {part}" if adapt else model
    paper_model = paper_name(row["config"]["model"]["bottleneck"])
    out = {
        "db": str(store.path),
        "run": run,
        "lineage": stages,
        "label": label,
        "model": model,
        "paper_model": paper_model,
        "part": part,
        "what": what,
        "episodes": episodes,
        "points": points,
    }
    return {**out, "missing": missing} if missing else out
