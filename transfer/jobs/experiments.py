"""The reporting commands (`export`, `plot`): registry in, files out.

Torch-free, like everything it imports: these commands never train (a test checks).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from domains.registry import domain_spec
from transfer.codebook_stats import dead_codes, perplexity, usage_drift
from transfer.config import paper_name
from transfer.errors import UserError
from transfer.io import atomic_write_bytes
from transfer.report import plots
from transfer.report.collect import (
    adapted_label,
    best_trials,
    curves,
    pretrain_id,
    pretrain_label,
    source_usage,
    sweep_config,
    table_rows,
    usage,
)
from transfer.report.pictures import draw_topdown
from transfer.report.table import FORMATS, build_table, split_by_goal
from transfer.runs.refs import refuse_oracle, run_of
from transfer.runs.store import RunStore

# What `export --by` can cut each row by: one row per value, each with its own intervals.
SPLITS = {"goal": split_by_goal}


def check_export(fmt: str, by: str | None, out: Path | None) -> None:
    """`export`'s own options, checked before the registry is read (or found missing)."""
    if fmt not in FORMATS:
        raise UserError(f"unknown format {fmt!r}; allowed: {', '.join(FORMATS)}")
    if by is not None and by not in SPLITS:
        raise UserError(f"unknown --by {by!r}; allowed: {', '.join(SPLITS)}")
    if out is not None and Path(out).is_dir():
        raise UserError(f"--out {out} is a directory; give a file path")


def check_plot(sweeps: list[str]) -> None:
    """`plot`'s own options, checked before the registry is read (or found missing)."""
    if not sweeps:
        raise UserError("give at least one --sweep ID (see `transfer sweep`)")


def export(
    store: RunStore,
    sweeps: list[str],
    runs: list[str],
    fmt: str,
    out: Path | None = None,
    allow_oracle: bool = False,
    by: str | None = None,
) -> str:
    """The comparison table in one format (md, csv, latex, json); written atomically to `out` if given.

    Rows whose agent was pretrained on privileged perception (an oracle backbone) are refused
    unless `allow_oracle`; allowed, their model name carries the backbone's name. `by` ("goal")
    cuts every row into one row per goal category."""
    check_export(fmt, by, out)
    for source in [run_of(sweep_config(store, s)["source"]) for s in sweeps] + [
        pretrain_id(store, r) for r in runs
    ]:
        refuse_oracle(store.get(source), allow_oracle)
    rows = table_rows(store, sweeps, runs)
    text = FORMATS[fmt](build_table(SPLITS[by](rows) if by else rows))
    if out is not None:
        atomic_write_bytes(Path(out), text.encode())
    return text


# What `plot` writes only when its sweeps have it: a pretraining curve (not for shipped agents
# that came without one) and the codebook's usage (not for EmbCLIP alone).
OPTIONAL_PLOTS = {
    "pretrain_curves": "pretrain-curves.png",
    "codebook_usage": "codebook-usage.png",
    "codebook": "codebook.json",
}


def plot(store: RunStore, sweeps: list[str], out_dir: Path) -> dict[str, Path]:
    """Curves (pretraining and adaptation SR), code usage heatmaps, top-down maps, codebook.json."""
    check_plot(sweeps)
    out_dir = Path(out_dir)
    cfgs = {s: sweep_config(store, s) for s in sweeps}
    pre: dict[str, list[str]] = {}
    ada: dict[str, list[str]] = {}
    styles: dict[
        str, tuple[str, str]
    ] = {}  # label -> (paper model, fine-tuned part): one colour a model in every figure
    usages: dict[str, np.ndarray] = {}
    diag: dict[str, dict] = {}
    maps: list[tuple[str, Path]] = []
    for s, c in cfgs.items():
        source = run_of(c["source"])
        src = store.get(source)
        name = pretrain_label(store, source)
        model = paper_name(src["config"]["model"]["bottleneck"])
        styles[name] = (model, "pretraining")
        if source not in pre.setdefault(name, []):  # two sweeps of one source (two --freeze) share its curve
            pre[name].append(source)
        best = best_trials(store, s, c["best_lr"])
        # What was adapted and how, so that two sweeps of one source (another --freeze, or a
        # kickstarted one) never share a curve, a heatmap or a codebook.json entry.
        part = adapted_label(store.get(best[0]["run"])["config"])
        adapted = f"{name}, {part}"
        ada.setdefault(f"{adapted} (lr {c['best_lr']:g})", []).extend(t["run"] for t in best)
        styles[f"{adapted} (lr {c['best_lr']:g})"] = (model, part)
        u_src = source_usage(store, src)
        u_zero = usage(store, next(iter(c["summary"]["zero_shot"].values())))
        u_ada = usage(store, best[0]["test_eval"])
        if (
            u_src is not None and u_zero is not None and u_ada is not None
        ):  # a codebook agent's evaluations all carry usage
            usages.update(
                {
                    f"{name}: pretrain ({src['config']['domain']['name']})": u_src,
                    f"{name}: zero-shot ({c['domain']})": u_zero,
                    f"{adapted} ({c['domain']})": u_ada,
                }
            )
            diag[adapted] = {
                "pretrain_perplexity": perplexity(u_src),
                "pretrain_dead_codes": dead_codes(u_src),
                "adapted_perplexity": perplexity(u_ada),
                "adapted_dead_codes": dead_codes(u_ada),
                "drift_zero_shot_bits": usage_drift(u_src, u_zero),
                "drift_adapted_bits": usage_drift(u_src, u_ada),
            }
        maps.append((adapted, _topdown(store, best[0]["test_eval"], out_dir / f"topdown-{s}.png")))
    paths: dict[str, Path] = {}
    if pre_curves := curves(
        store, pre
    ):  # none when every source is a shipped agent that came without its curve
        paths["pretrain_curves"] = plots.plot_curves(
            pre_curves,
            out_dir / OPTIONAL_PLOTS["pretrain_curves"],
            title="pretraining (train SR, last 100 episodes)",
            styles=styles,
        )
    paths["adapt_curves"] = plots.plot_curves(
        curves(store, ada),
        out_dir / "adapt-curves.png",
        title="adaptation (train SR, last 100 episodes)",
        styles=styles,
    )
    paths["topdown"] = plots.plot_topdown_grid(maps, out_dir / "topdown.png")
    if usages:
        paths["codebook_usage"] = plots.plot_usage_heatmap(
            usages, out_dir / OPTIONAL_PLOTS["codebook_usage"], title="mean code usage (16 x 16)"
        )
        paths["codebook"] = atomic_write_bytes(
            out_dir / OPTIONAL_PLOTS["codebook"], json.dumps(diag, indent=1).encode()
        )
    # The optional pictures a plot of other sweeps wrote into the same folder would otherwise stay
    # beside this one's, looking like its own.
    for key, file in OPTIONAL_PLOTS.items():
        if key not in paths:
            (out_dir / file).unlink(missing_ok=True)
    for stale in set(out_dir.glob("topdown-*.png")) - {path for _, path in maps}:
        stale.unlink(missing_ok=True)
    return paths


def _topdown(store: RunStore, eval_run: str, out: Path) -> Path:
    """The eval run's episode that travelled furthest (the first such), drawn on its house."""
    c = store.get(eval_run)["config"]
    episodes = store.episodes(eval_run)
    ep = max(episodes, key=lambda e: (len({tuple(p) for p in e["positions"]}), -e["episode"]))
    spec = domain_spec(c["domain"])
    house = spec.generate(ep["house"], c["split"])
    traj = [(x, y, float("nan")) for x, y in ep["positions"]]  # episodes keep positions, not headings
    return draw_topdown(
        house,
        traj,
        out,
        goal_category=ep["goal"],
        success=ep["success"],
        title=f"{c['domain']} {c['split']} episode {ep['episode']}, goal {ep['goal']}, {ep['length']} steps",
    )
