"""Learning curves: pretrain each model with a preset in the houses, then plot SR against steps.

Every run is a real `pretrain` into one registry (default benchmarks/out/curves.db), so the
curves are read back from the same SQLite rows `transfer runs` shows. Writes a PNG and a JSON
(per run: model, backbone, steps, train SR by step, final val metrics) and prints the JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from transfer.io import atomic_write_bytes
from transfer.runs.store import RunStore
from transfer.training import pretrain, resolve_config


def plot(curves: list[dict], out: Path) -> Path:
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 4.2), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for c in curves:
        ax.plot([p[0] for p in c["train_sr"]], [p[1] for p in c["train_sr"]], label=f"{c['model']} ({c['backbone']})")
    ax.set_xlabel("env steps")
    ax.set_ylabel("train SR (last 100 episodes)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("pybullet-houses pretraining")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return atomic_write_bytes(out, buf.getvalue())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--models", default="baseline,codebook")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--db", type=Path, default=Path("benchmarks/out/curves.db"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/learning_curve"))
    args = ap.parse_args()
    args.db.parent.mkdir(parents=True, exist_ok=True)
    curves = []
    for model in args.models.split(","):
        cfg = resolve_config("pybullet-houses", model, args.preset, None, args.sets)
        run = pretrain(cfg, args.db)
        store = RunStore.open(args.db)
        row = store.get(run)
        curves.append({"run": run, "model": model, "backbone": cfg.model.backbone, "preset": args.preset,
                       "train_sr": [(m["step"], m["value"]) for m in store.metrics(run, "train/success_rate")],
                       "summary": row["summary"]})
    result = {"png": str(plot(curves, args.out.with_suffix(".png"))), "runs": curves}
    atomic_write_bytes(args.out.with_suffix(".json"), json.dumps(result, indent=1).encode())
    print(json.dumps({"png": result["png"], "runs": [{k: c[k] for k in ("run", "model", "backbone", "summary")} for c in curves]}))


if __name__ == "__main__":
    main()
