"""Two evaluations of the same manifest episodes, paired: successes of each, the episodes only one
solved, and McNemar's exact two-sided p (transfer.report.table.mcnemar_p). Prints JSON.

    python probes/paired_evals.py --a exp/sem.db#r-411e1d69 --b exp/sem.db#r-81e7ded1

Each of --a and --b is an eval run (`transfer eval --run ...` prints its id), as `FILE.db#RUN`
or `RUN` of --db. Both must have been scored on the same episode manifest.

With comma lists, one eval run per seed in the same seed order on both sides (`--a A0,A1,A2
--b B0,B1,B2`), it prints each seed's pair and the pooled difference b minus a of every table
column with its paired 95% bootstrap interval (transfer.report.table.paired_difference, as
`transfer export` computes it): for two agents whose table labels do not pair them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from registry_refs import run_refs

from transfer.report.collect import scores
from transfer.report.table import EpisodeScore, TableRow, mcnemar_p, paired_difference
from transfer.runs.store import RunStore


def scored(db: Path, run: str) -> tuple[str, list[EpisodeScore]]:
    """An eval run's manifest digest and its episodes, read once for both the counts and the pooled difference."""
    store = RunStore.open(db)
    row = store.get(run)
    if row["kind"] != "eval":
        raise SystemExit(f"{run}: a {row['kind']} run; allowed: an eval run")
    manifest = (row["summary"] or {}).get("manifest")
    if manifest is None:
        raise SystemExit(
            f"{run}: no episode manifest in its summary (not a finished evaluation?); allowed: a finished eval run"
        )
    return str(manifest), scores(store, run)


def paired(a: dict[int, bool], b: dict[int, bool]) -> dict[str, float | int]:
    if set(a) != set(b):
        raise SystemExit(
            f"the two evaluations played different episodes ({len(a)} and {len(b)}); allowed: the same manifest episodes"
        )
    only_a = sum(a[k] and not b[k] for k in a)
    only_b = sum(b[k] and not a[k] for k in a)
    return {
        "episodes": len(a),
        "a_successes": sum(a.values()),
        "b_successes": sum(b.values()),
        "only_a": only_a,
        "only_b": only_b,
        "p": mcnemar_p(only_a, only_b),
    }


def paired_runs(refs_a: list[tuple[Path, str]], refs_b: list[tuple[Path, str]]) -> dict:
    """One pair: its counts. Several (one eval run per seed, the same seed order on both sides):
    each seed's counts and the pooled difference b minus a of every table column, paired."""
    if len(refs_a) != len(refs_b) or not refs_a:
        raise SystemExit(
            f"--a names {len(refs_a)} eval runs and --b {len(refs_b)}; allowed: as many on each side, one per seed"
        )
    pairs, sides = [], {"a": {}, "b": {}}
    for seed, ((db_a, run_a), (db_b, run_b)) in enumerate(zip(refs_a, refs_b)):
        (man_a, a), (man_b, b) = scored(db_a, run_a), scored(db_b, run_b)
        if man_a != man_b:
            raise SystemExit(
                f"{run_a} and {run_b} were scored on different episode manifests ({man_a}, {man_b}); allowed: the same manifest"
            )
        pairs.append(
            {
                "a": f"{db_a}#{run_a}",
                "b": f"{db_b}#{run_b}",
                **paired({e.episode: e.success for e in a}, {e.episode: e.success for e in b}),
            }
        )
        sides["a"][seed], sides["b"][seed] = a, b
    if len(pairs) == 1:
        return pairs[0]
    rows = [TableRow("", "", side, None, by_seed) for side, by_seed in sides.items()]
    pooled = {k: {"mean": v.mean, "lo": v.lo, "hi": v.hi} for k, v in paired_difference(*rows).items()}
    return {"seeds": pairs, "b_minus_a": pooled}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", help="the first eval run: RUN or FILE.db#RUN")
    ap.add_argument("--b", help="the second eval run")
    ap.add_argument("--db", type=Path, default=Path("runs.db"))
    ap.add_argument(
        "--smoke",
        action="store_true",
        help="a hand-built pair, no registry: checks that the script still runs (tests/test_probes.py)",
    )
    args = ap.parse_args()
    if args.smoke:
        print(
            json.dumps(
                {
                    "a": "smoke",
                    "b": "smoke",
                    **paired({0: True, 1: True, 2: False}, {0: False, 1: True, 2: False}),
                }
            )
        )
        return
    if not args.a or not args.b:
        raise SystemExit("give --a and --b: two eval runs")
    result = paired_runs(run_refs(args.a, args.db), run_refs(args.b, args.db))
    print(json.dumps(result, indent=None if "seeds" not in result else 1))


if __name__ == "__main__":
    main()
