"""Val SR and SPL against env steps: score each checkpoint of pretrain runs on the val manifest, then plot.

The paper's convergence claim is about this curve. Each checkpoint is scored with `transfer eval`'s
own code (`record_eval`: manifest episodes 0..N-1, recorded as an eval run in the run's registry),
and a checkpoint already scored on as many episodes is read back, not played again. Runs may come
from several registries (`FILE.db#RUN`). Writes a PNG and a JSON, prints the JSON.

    python probes/val_curve.py --runs exp/a.db#r-1,exp/b.db#r-2 --episodes 50 --out docs/val-curve

`--lineage` draws a run and the runs it branched from as one curve; `--scored-only` plots only
what is already scored (for example the 200-episode evaluations of a long chain).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import textwrap
from pathlib import Path

from registry_refs import run_refs

from transfer.config import paper_name
from transfer.io import atomic_write_bytes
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
    db: Path, run: str, episodes: int, every: int = 1, follow: bool = False, scored_only: bool = False
) -> dict:
    """Val SR and SPL at every `every`-th checkpoint of `run` (and, with `follow`, of the runs it
    branched from); `scored_only` plays no episode and keeps only checkpoints already scored. An
    adaptation's curve starts at step 0 with its source played zero-shot in the target domain."""
    store = RunStore.open(db)
    row = store.get(run)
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
        "db": str(db),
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


def legend_names(curves: list[dict]) -> tuple[dict[str, str], str | None]:
    """label -> its legend name, and what every curve's model shares beyond its paper name (written
    once, under the figure), when they share all of it: the 2M agents' labels run to 150 characters."""
    rests = {c["model"].removeprefix(c["model"].split(" ")[0]) for c in curves}
    if len(rests) != 1 or not (rest := rests.pop().strip()):
        return {c["label"]: c["label"] for c in curves}, None
    return {c["label"]: f"{c['model'].split(' ')[0]}, {c['part']}" for c in curves}, rest


def _paper_model(curve: dict) -> str:
    """A curve's paper model: recorded since 2026-12-25; for a curve JSON written before, its label's paper name."""
    from transfer.report.table import AgentKey

    return curve.get("paper_model") or AgentKey.parse(curve["model"]).model


def _lighter(colour: tuple[float, float, float, float], step: int) -> tuple[float, float, float, float]:
    """`colour` mixed towards white by 35% a step: the n-th agent of one paper model."""
    mix = min(0.35 * step, 0.8)
    r, g, b, a = colour
    return (r + (1 - r) * mix, g + (1 - g) * mix, b + (1 - b) * mix, a)


def plot(curves: list[dict], out: Path, goal: float | None, per_run: bool = False) -> Path:
    """One line per label: the mean over its runs (seeds) with a min..max band, or (`per_run`) one
    line per run. Colour names the model, line style the fine-tuned part."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import EngFormatter

    from transfer.report.plots import mean_band, model_colour, part_style

    groups: dict[str, list[dict]] = {}
    for c in curves:
        groups.setdefault(c["run"] if per_run else c["label"], []).append(c)
    names, shared = legend_names(curves)
    # A second agent of one paper model (another recipe) keeps the colour, in a lighter shade.
    shades: dict[str, list[str]] = {}
    for c in curves:
        if c["model"] not in shades.setdefault(_paper_model(c), []):
            shades[_paper_model(c)].append(c["model"])
    colours = {m: _lighter(model_colour(pm), i) for pm, ms in shades.items() for i, m in enumerate(ms)}
    fig = Figure(figsize=(11, 4.2), dpi=110)
    FigureCanvasAgg(fig)
    # One of two fixed scales, so that figures of one experiment still compare: 0..0.5 while no
    # point passes 0.5 (adaptation SRs here are 0.1-0.3), else 0..1.
    top = (
        1.0 if any(p[k] > 0.5 for c in curves for p in c["points"] for k in ("success_rate", "spl")) else 0.5
    )
    for i, (key, name) in enumerate((("success_rate", "val SR"), ("spl", "val SPL"))):
        ax = fig.add_subplot(1, 2, i + 1)
        for members in groups.values():
            first = members[0]
            style = {"color": colours[first["model"]], "ls": part_style(first["part"]), "marker": "o"}
            seeds = {
                j: [(p["step"], p[key]) for p in m["points"]] for j, m in enumerate(members) if m["points"]
            }
            if not seeds:
                continue
            if len(seeds) == 1:
                (pts,) = seeds.values()
                runs = " > ".join(first["lineage"])
                ax.plot(
                    [s for s, _ in pts],
                    [v for _, v in pts],
                    label=f"{names[first['label']]} ({runs})",
                    **style,
                )
                continue
            grid, mean, low, high = mean_band(first["label"], seeds)
            ax.plot(
                grid,
                mean,
                label=f"{names[first['label']]} (mean of {len(seeds)} runs, band min..max)",
                **style,
            )
            ax.fill_between(grid, low, high, color=style["color"], alpha=0.12, lw=0)
        if goal is not None and key == "success_rate":
            ax.axhline(goal, color="grey", ls="--", lw=1, label=f"goal: SR {goal:g}")
        ax.set_xlabel(
            "env steps"
            + (" of adaptation (0: zero-shot)" if any("adaptation" in c["what"] for c in curves) else "")
        )
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 50k, 2M: tick labels that do not run together
        ax.set_ylabel(f"{name} ({curves[0]['episodes']} episodes)" if curves else name)
        ax.set_ylim(0, top)
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=8, loc="upper center", bbox_to_anchor=(1.1, -0.14))
    title = f"{' / '.join(dict.fromkeys(c['what'] for c in curves)) or 'no runs'}, val manifest"
    fig.suptitle(title + (f"\nevery agent: {textwrap.fill(shared, 150)}" if shared else ""), fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return atomic_write_bytes(out, buf.getvalue())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", required=True, help="comma list of RUN (from --db) or FILE.db#RUN")
    ap.add_argument("--db", type=Path, default=Path("runs.db"))
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--every", type=int, default=1, help="score every k-th checkpoint")
    ap.add_argument(
        "--lineage",
        action="store_true",
        help="follow each run back through the runs it branched from (pretrain --branch): one curve",
    )
    ap.add_argument(
        "--scored-only",
        action="store_true",
        help="play no episode: only the checkpoints already scored on --episodes episodes",
    )
    ap.add_argument("--goal", type=float, default=None)
    ap.add_argument(
        "--per-run", action="store_true", help="one line per run, not the mean of each label's runs"
    )
    ap.add_argument("--out", type=Path, default=Path("probes/out/val_curve"))
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.episodes = 2
    pairs = run_refs(args.runs, args.db)
    curves = [curve(db, run, args.episodes, args.every, args.lineage, args.scored_only) for db, run in pairs]
    for c in curves:
        if c.get("missing"):
            print(
                f"{c['run']}: {len(c['missing'])} checkpoint(s) unscored and no longer on disk, left out of the curve",
                file=sys.stderr,
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "png": str(plot(curves, args.out.with_suffix(".png"), args.goal, args.per_run)),
        "curves": curves,
    }
    atomic_write_bytes(args.out.with_suffix(".json"), json.dumps(result, indent=1).encode())
    print(json.dumps(result))


if __name__ == "__main__":
    main()
