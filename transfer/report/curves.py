"""The val curves' figure: one line per agent (the mean over its seeds, with a min..max band), colour
for the model and line style for the fine-tuned part, as every figure here (`report.plots`)."""

from __future__ import annotations

import io
import textwrap
from pathlib import Path
from typing import Any

from transfer.io import atomic_write_bytes
from transfer.report.plots import mean_band, model_colour, part_style
from transfer.report.table import AgentKey


def legend_names(curves: list[dict]) -> tuple[dict[str, str], str | None]:
    """label -> its legend name, and what every curve's model shares beyond its paper name (written
    once, under the figure), when they share all of it: the 2M agents' labels run to 150 characters."""
    rests = {c["model"].removeprefix(c["model"].split(" ")[0]) for c in curves}
    if len(rests) != 1 or not (rest := rests.pop().strip()):
        return {c["label"]: c["label"] for c in curves}, None
    return {c["label"]: f"{c['model'].split(' ')[0]}, {c['part']}" for c in curves}, rest


def _paper_model(curve: dict) -> str:
    """A curve's paper model: recorded since 2026-12-25; for a curve JSON written before, its label's paper name."""
    return curve.get("paper_model") or AgentKey.parse(curve["model"]).model


def _lighter(colour: tuple[float, float, float, float], step: int) -> tuple[float, float, float, float]:
    """`colour` mixed towards white by 35% a step: the n-th agent of one paper model."""
    mix = min(0.35 * step, 0.8)
    r, g, b, a = colour
    return (r + (1 - r) * mix, g + (1 - g) * mix, b + (1 - b) * mix, a)


def plot_curves(curves: list[dict], out: Path, goal: float | None, per_run: bool = False) -> Path:
    """One line per label: the mean over its runs (seeds) with a min..max band, or (`per_run`) one
    line per run. Colour names the model, line style the fine-tuned part."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import EngFormatter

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
            style: dict[str, Any] = {
                "color": colours[first["model"]],
                "ls": part_style(first["part"]),
                "marker": "o",
            }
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
