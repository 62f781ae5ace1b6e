"""`transfer`: typer wiring only. Each command calls one function of transfer.api and prints."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from transfer import api
from transfer.api import UserError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Pretrain an ObjectNav agent in one simulator, adapt it to another, compare agents.")
err = Console(stderr=True, soft_wrap=True)
out = Console()

Domain = Annotated[str, typer.Option(help="Domain name: pybullet-houses or sapien-scenes.")]
Goals = Annotated[str | None, typer.Option(help="Comma-separated goal set, a subset of the 16 categories; default the domain's.")]
Split = Annotated[str, typer.Option(help="Split: train, val or test.")]
Resolution = Annotated[int | None, typer.Option(help="Square frame size in pixels (16 to 1024); default the domain's 64.")]


def _fail(message: str) -> None:
    err.print(f"error: {message}", markup=False, highlight=False)
    raise typer.Exit(2)


def _goals(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(g.strip() for g in text.split(",") if g.strip())


@app.command("eval")
def eval_cmd(
    domain: Domain = "pybullet-houses",
    agent: Annotated[str, typer.Option(help="Agent: expert or random.")] = "expert",
    split: Split = "val",
    episodes: Annotated[int, typer.Option(help="Number of seeded episodes.")] = 50,
    seed: Annotated[int, typer.Option(help="First episode seed; episode i uses seed + i.")] = 0,
    resolution: Resolution = None,
    goals: Goals = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")] = False,
) -> None:
    """Evaluate an agent: SR, EL, SPL, SEL, curvature, invalid actions, action histogram."""
    try:
        with Progress(TextColumn("[bold]eval"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=err, transient=True, disable=as_json or not err.is_terminal) as bar:
            task = bar.add_task("episodes", total=episodes)
            result = api.evaluate(domain, agent, split, episodes, resolution, seed, on_episode=lambda i, r: bar.advance(task), goals=_goals(goals))
    except UserError as e:
        _fail(str(e))
    if as_json:
        sys.stdout.write(json.dumps(result.to_json()) + "\n")
        return
    m = result.summary
    table = Table(title=f"{agent} on {domain} / {split}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    rows = [("episodes", f"{m['episodes']}"), ("SR", f"{m['success_rate']:.3f}"), ("EL", f"{m['episode_length']:.1f}"), ("SPL", f"{m['spl']:.3f}"),
            ("SEL", f"{m['sel']:.3f}"), ("Curvature", f"{m['curvature']:.3f}"), ("Invalid actions %", f"{m['invalid_action_pct']:.2f}")]
    rows += [(f"  {name}", f"{frac:.3f}") for name, frac in m["action_histogram"].items()]
    for row in rows:
        table.add_row(*row)
    out.print(table)


@app.command("render")
def render_cmd(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for frames/, frames.png, topdown.png, house.json.")],
    domain: Domain = "pybullet-houses",
    house: Annotated[int, typer.Option(help="House index within the split.")] = 0,
    split: Split = "val",
    agent: Annotated[str, typer.Option(help="Agent: expert or random.")] = "expert",
    seed: Annotated[int, typer.Option(help="Episode seed (goal and start).")] = 0,
    resolution: Resolution = None,
    house_json: Annotated[Path | None, typer.Option(help="Render this house spec (JSON) instead of a generated one.")] = None,
    goals: Goals = None,
) -> None:
    """Run one episode in a house and write its egocentric frames and a top-down map as PNG."""
    try:
        r = api.render(domain, out_dir, house, split, agent, resolution, seed, house_json, _goals(goals))
    except UserError as e:
        _fail(str(e))
    rec = r.record
    out.print(f"goal {rec.goal}: {'success' if rec.success else 'failure'} in {rec.length} steps")
    out.print(f"wrote {len(r.frames)} frames to {r.out / 'frames'}, {r.strip}, {r.topdown}")


@app.command("house")
def house_cmd(
    out_file: Annotated[Path, typer.Option("--out", help="Where to write the house spec JSON.")],
    domain: Domain = "pybullet-houses",
    house: Annotated[int, typer.Option(help="House index within the split.")] = 0,
    split: Split = "val",
) -> None:
    """Write a generated house's spec as JSON (the input `render --house-json` takes)."""
    try:
        path = api.export_house(domain, split, house, out_file)
    except UserError as e:
        _fail(str(e))
    out.print(f"wrote {path}")


@app.command("gap")
def gap_cmd(
    out_file: Annotated[Path, typer.Option("--out", help="Where to write the PNG.")] = Path("docs/domain-gap.png"),
    category: Annotated[str, typer.Option(help="Goal category shown in both domains (a goal of both).")] = "Sofa",
    resolution: Annotated[int, typer.Option(help="Frame size in pixels.")] = 128,
) -> None:
    """Picture the visual gap: the same goal category and a first view in both domains, side by side."""
    try:
        path = api.domain_gap(category, out_file, resolution=resolution)
    except UserError as e:
        _fail(str(e))
    out.print(f"wrote {path}")


def main() -> None:
    """Console entry: usage errors (a bad option value, an unknown option) become one line, exit 2."""
    # typer vendors click; its public names are Exit, Abort and BadParameter, whose base
    # (UsageError, itself a ClickException) covers every usage error.
    usage_error = typer.BadParameter.__mro__[1]
    try:
        code = app(standalone_mode=False)
    except typer.Exit as e:
        code = e.exit_code
    except typer.Abort:
        code = 130
    except usage_error as e:
        err.print(f"error: {e.format_message()}", markup=False, highlight=False)
        code = 2
    raise SystemExit(code or 0)


if __name__ == "__main__":
    main()
