"""`transfer report`: one experiment's sweeps as one page a collaborator opens, from the registry
alone: the table with its paired differences, the curves, maps and codebook diagnostics `plot`
draws, one video per adapted agent, and the commands, commit and recipe behind them. Written to a
temporary folder beside OUT and moved in whole, so a failed report leaves OUT as it was."""

from __future__ import annotations

import datetime
import shutil
import tempfile
from dataclasses import fields
from pathlib import Path
from typing import Any

from transfer.errors import UserError
from transfer.io import atomic_write_bytes
from transfer.jobs.experiments import export, plot
from transfer.jobs.render import check_out
from transfer.jobs.videos import sweep_videos
from transfer.report.collect import model_key, sweep_config, table_rows
from transfer.report.page import Page, Picture, Video, diagnostics_of, render_page
from transfer.report.table import build_table, to_html
from transfer.requests import SweepSpec
from transfer.runs.store import RunStore, code_version

PAGE = "index.html"
CAPTIONS = {
    "pretrain_curves": "Pretraining: train SR (last 100 episodes) against env steps",
    "adapt_curves": "Adaptation: train SR (last 100 episodes) against env steps",
    "codebook_usage": "Mean code usage: pretraining, zero-shot and adapted",
    "topdown": "Each adapted agent's furthest-travelled test episode",
}


def spec_of(config: dict) -> SweepSpec:
    """A stored sweep's spec (its row's config) back as the SweepSpec that made it."""
    names = {f.name for f in fields(SweepSpec)}
    values: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) else v for k, v in config.items() if k in names
    }
    return SweepSpec(**values)


def report(store: RunStore, sweeps: list[str], out: Path) -> Path:
    """Write OUT/index.html with its pictures, videos and table.json beside it; returns the page."""
    if not sweeps:
        raise UserError("no sweep given; allowed: --sweep SWEEP (repeatable; see `transfer runs`)")
    out = Path(out)
    check_out(out, folder=True)
    if out.is_dir() and any(out.iterdir()) and not (out / PAGE).is_file():
        # a report replaces its folder whole: never one that holds something else
        raise UserError(
            f"--out {out} is a folder with no {PAGE}; allowed: a new path or an earlier report's folder"
        )
    specs = [
        spec_of(sweep_config(store, s)) for s in sweeps
    ]  # unknown or unfinished: one line, nothing written
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        table = build_table(table_rows(store, sweeps, []))
        export(store, sweeps, [], "json", tmp / "table.json")  # the numbers the page shows, as JSON
        drawn = plot(store, sweeps, tmp / "plots")
        pictures = [Picture(CAPTIONS[k], f"plots/{p.name}") for k, p in drawn.items() if k in CAPTIONS]
        videos = []
        for sweep, spec in zip(sweeps, specs):
            mp4, gif = sweep_videos(store, [sweep], 1, tmp / "videos")[:2]
            what = f"{model_key(store, spec.source).name} adapted to {spec.domain}, {spec.freeze} frozen"
            videos.append(
                Video(
                    f"{what} (sweep {sweep}): test episode 0",
                    f"videos/{sweep}/{mp4.name}",
                    f"videos/{sweep}/{gif.name}",
                )
            )
        diag = (tmp / "plots" / "codebook.json").read_text() if "codebook" in drawn else "{}"
        page = Page(
            title=f"transfer: {', '.join(sweeps)}",
            commit=code_version(),
            made=datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
            table=to_html(table),
            commands=[
                *(s.command() for s in specs),
                "transfer report " + " ".join(f"--sweep {s}" for s in sweeps) + f" --out {out}",
            ],
            pictures=pictures,
            videos=videos,
            diagnostics=diagnostics_of(diag),
        )
        atomic_write_bytes(tmp / PAGE, render_page(page).encode())
        if out.exists():
            shutil.rmtree(out)
        tmp.replace(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out / PAGE
