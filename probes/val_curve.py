"""Val SR and SPL against env steps, for runs of several registries: `transfer curve` (transfer.jobs.curves,
transfer.report.curves) on `FILE.db#RUN` references. Within one registry, use the command.

Each checkpoint is scored with `transfer eval`'s own code (`record_eval`: manifest episodes 0..N-1,
recorded as an eval run in the run's registry), and a checkpoint already scored on as many episodes
is read back, not played again. Writes a PNG and a JSON, prints the JSON.

    python probes/val_curve.py --runs exp/a.db#r-1,exp/b.db#r-2 --episodes 50 --out docs/val-curve

`--lineage` draws a run and the runs it branched from as one curve; `--scored-only` plots only
what is already scored (for example the 200-episode evaluations of a long chain).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from registry_refs import run_refs

from transfer.io import atomic_write_bytes
from transfer.jobs.curves import curve
from transfer.report.curves import plot_curves as plot
from transfer.runs.store import RunStore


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
    curves = [
        curve(RunStore.open(db), run, args.episodes, args.every, args.lineage, args.scored_only)
        for db, run in pairs
    ]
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
