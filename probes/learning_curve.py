"""Learning curves: pretrain each model with a preset in the houses, then plot SR against steps.

Every run is a real `pretrain` into one registry (default probes/out/curves.db), so the
curves are read back from the same SQLite rows `transfer runs` shows. Writes a PNG and a JSON
(per run: model, backbone, steps, train SR by step, final val metrics) and prints the JSON.
`--runs ID,ID` plots runs already in the registry (finished or stopped) instead of training; an
item `FILE.db#ID` takes that run from another registry, so screens kept apart plot together.
Curves are labelled as tables label agents (model, backbone, and every switch not the paper's).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from registry_refs import run_refs

from transfer.config import MODELS, Config
from transfer.io import atomic_write_bytes
from transfer.jobs.training import pretrain, resolve_config
from transfer.metric_names import TRAIN_SR
from transfer.report.collect import pretrain_label
from transfer.runs.store import RunStore


def plot(curves: list[dict], out: Path, goal: float | None = None) -> Path:
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import EngFormatter

    fig = Figure(figsize=(7, 4.2), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for c in curves:
        steps, sr = [p[0] for p in c["train_sr"]], [p[1] for p in c["train_sr"]]
        (line,) = ax.plot(steps, sr, alpha=0.25, lw=0.8)
        k = max(1, len(sr) // 40)  # a running mean over ~1/40 of the run: the raw rolling SR is noisy
        smooth = [
            sum(sr[max(0, i - k + 1) : i + 1]) / len(sr[max(0, i - k + 1) : i + 1]) for i in range(len(sr))
        ]
        ax.plot(steps, smooth, color=line.get_color(), label=c["label"])
    if goal is not None:
        ax.axhline(goal, color="grey", ls="--", lw=1, label=f"goal: SR {goal:g}")
    ax.set_xlabel("env steps")
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 50k, 2M: tick labels that do not run together
    ax.set_ylabel("train SR (last 100 episodes)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    # below the axes: long labels name every switch
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14))
    ax.set_title("pybullet-houses pretraining")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return atomic_write_bytes(out, buf.getvalue())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--models", default="baseline,codebook")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--db", type=Path, default=Path("probes/out/curves.db"))
    ap.add_argument("--out", type=Path, default=Path("probes/out/learning_curve"))
    ap.add_argument("--goal", type=float, default=None, help="draw this SR as a dashed line")
    ap.add_argument(
        "--runs", default="", help="plot these registry runs (comma-separated ids) instead of training"
    )
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="tiny sizes, seconds: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        args.preset, args.models = "smoke", "baseline,codebook"
    runs = run_refs(args.runs, args.db)
    args.db.parent.mkdir(parents=True, exist_ok=True)
    if not runs:  # --models, --preset and --set apply only here
        for model in args.models.split(","):
            runs.append(
                (
                    args.db,
                    pretrain(
                        resolve_config("pybullet-houses", model, args.preset, None, args.sets),
                        RunStore.open(args.db),
                    ),
                )
            )
    curves = []
    for db, run in runs:
        store = RunStore.open(db)
        row = store.get(run)
        cfg = Config.model_validate(row["config"])
        model = next(name for name, (b, _) in MODELS.items() if b == cfg.model.bottleneck)
        curves.append(
            {
                "run": run,
                "label": pretrain_label(store, run),
                "model": model,
                "backbone": cfg.model.backbone,
                "shaping": cfg.domain.reward.shaping,
                "status": row["status"],
                "preset": None if args.runs else args.preset,
                "train_sr": [(m["step"], m["value"]) for m in store.metrics(run, TRAIN_SR)],
                "summary": row["summary"],
            }
        )
    result = {"png": str(plot(curves, args.out.with_suffix(".png"), args.goal)), "runs": curves}
    atomic_write_bytes(args.out.with_suffix(".json"), json.dumps(result, indent=1).encode())
    print(
        json.dumps(
            {
                "png": result["png"],
                "runs": [
                    {k: c[k] for k in ("run", "label", "model", "backbone", "shaping", "status", "summary")}
                    for c in curves
                ],
            }
        )
    )


if __name__ == "__main__":
    main()
