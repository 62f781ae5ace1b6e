"""`transfer`: typer wiring only. Each command calls functions of transfer.api, the one module
it imports, and prints; a UserError anywhere becomes one line on stderr and exit code 2."""

from __future__ import annotations

import datetime
import functools
import json
import os
import sqlite3
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from transfer import api

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Pretrain an ObjectNav agent in one simulator, adapt it to another, compare agents.",
)
# No markup or emoji codes: agent labels hold square brackets ("EmbCLIP [sem_cnn]") and run ids
# colons, which rich would otherwise eat or turn into emoji.
err = Console(stderr=True, soft_wrap=True, emoji=False, markup=False)
out = Console(emoji=False, markup=False)


def _or(names: tuple[str, ...]) -> str:
    """A help text's list: "a, b or c"."""
    return f"{', '.join(names[:-1])} or {names[-1]}" if len(names) > 1 else names[0]


Domain = Annotated[str, typer.Option(help=f"Domain name: {_or(api.DOMAIN_NAMES)}.")]
Goals = Annotated[
    str | None,
    typer.Option(help="Comma-separated goal set, a subset of the 16 categories; default the domain's."),
]
Split = Annotated[str, typer.Option(help="Split: train, val or test.")]
HouseIndex = Annotated[int, typer.Option(help="House index within the split.")]
Db = Annotated[Path, typer.Option("--db", help="The run registry (SQLite file).")]
DEFAULT_DB = Path("runs.db")
Resolution = Annotated[
    int | None, typer.Option(help="Square frame size in pixels (16 to 1024); default the domain's 64.")
]


# Under torchrun (or --nproc) every rank runs the command; only rank 0 speaks.
MAIN_RANK = os.environ.get("RANK", "0") == "0"
IN_RANK = int(os.environ.get("WORLD_SIZE", "1")) > 1
Nproc = Annotated[
    int,
    typer.Option(
        help="Local ranks (DD-PPO on torch.distributed, started by torch's elastic launcher like torchrun); ignored inside torchrun, which sets the world."
    ),
]
Device = Annotated[
    str | None,
    typer.Option(help="Learner and acting device: auto, cpu or cuda (sets run.device; default cpu)."),
]


def _fail(message: str, code: int = 2) -> NoReturn:
    if MAIN_RANK:
        err.print(f"error: {message}", markup=False, highlight=False)
    raise typer.Exit(code)


F = TypeVar("F", bound=Callable[..., Any])


def command(name: str) -> Callable[[F], F]:
    """`app.command(name)`, with the one place that turns a UserError into its line and exit 2."""

    def register(fn: F) -> F:
        @functools.wraps(fn)  # typer reads the options from the wrapped signature
        def run(*args: Any, **kwargs: Any) -> Any:
            try:
                return fn(*args, **kwargs)
            except api.UserError as e:
                _fail(str(e))
            except api.RunInterrupted as e:  # Ctrl-C in a training run: where it stopped and how to go on
                if MAIN_RANK:
                    err.print(str(e), markup=False, highlight=False, soft_wrap=True)
                raise typer.Exit(130) from None
            except (
                sqlite3.DatabaseError
            ) as e:  # damage found past RunStore.open's checks (a registry cut short, say)
                _fail(str(api.unreadable_registry(kwargs.get("db", ""), e)))

        app.command(name)(run)
        return fn

    return register


def _argv(ctx: typer.Context) -> list[str]:
    """This command's arguments as given (less --nproc): what every rank runs."""
    args = [ctx.info_name or ""]
    for param in ctx.command.params:
        value = ctx.params.get(param.name)
        if param.name == "nproc" or value is None or (param.multiple and not value):
            continue
        if param.param_type_name == "argument":
            args.append(str(value))
            continue
        flag = next(o for o in param.opts if o.startswith("--"))
        if getattr(param, "is_flag", False):  # an Option; arguments were handled above
            args += [flag] if value else list(param.secondary_opts[:1])
        else:
            args += [a for v in (value if param.multiple else [value]) for a in (flag, str(v))]
    return args


def _spawn(ctx: typer.Context, nproc: int, db: Path, run: str | None = None) -> None:
    """Run this command on `nproc` local ranks; a crash names the run to resume, exit 1."""
    started = time.time()
    try:
        api.spawn(_argv(ctx), nproc)
    except api.RanksFailed as e:
        if e.user_error:
            raise typer.Exit(2) from None  # rank 0 printed it
        # marks dead runs crashed
        rows = [
            r
            for r in (api.list_runs(api.open_registry(db)) if db.exists() else [])
            if r["id"] == run or (run is None and r["started"] >= started)
        ]
        hint = "; ".join(_rank_hint(r, nproc, db) for r in rows)
        _fail(f"{e}{'; ' + hint if hint else ''}", code=1)


def _main_registry(db: Path) -> api.RunStore | None:
    """The command's registry on rank 0, opened once; None on the other ranks (the registry is rank 0's,
    and on another machine its file may not exist)."""
    return api.open_registry(db) if MAIN_RANK else None


def _rank_hint(run: dict, nproc: int, db: Path) -> str:
    if run["status"] == "finished":  # the ranks failed after rank 0 wrote the end: nothing to resume
        return f"run {run['id']} is finished (its results are in {db}); the failure came after it"
    return f"run {run['id']} is {run['status']}: `transfer resume {run['id']} --nproc {nproc} --db {db}` continues it"


def _goals(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(g.strip() for g in text.split(",") if g.strip())


@command("eval")
def eval_cmd(
    domain: Annotated[
        str | None,
        typer.Option(help=f"Domain name: {_or(api.DOMAIN_NAMES)} (default: pybullet-houses, or the run's)."),
    ] = None,
    agent: Annotated[
        str, typer.Option(help=f"Agent: {_or(api.AGENT_NAMES)} (ignored with --run).")
    ] = "expert",
    run: Annotated[
        str | None,
        typer.Option(
            help="Evaluate this trained run (RUN or RUN:STEP, or a shipped agent pretrained:NAME) instead of a reference agent; stored as an eval run."
        ),
    ] = None,
    checkpoint: Annotated[str, typer.Option(help="With --run: latest or a step.")] = "latest",
    db: Db = DEFAULT_DB,
    split: Split = "val",
    episodes: Annotated[int, typer.Option(help="Number of seeded episodes.")] = 50,
    seed: Annotated[int, typer.Option(help="First episode seed; episode i uses seed + i.")] = 0,
    resolution: Resolution = None,
    goals: Goals = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON object instead of a table.")
    ] = False,
    videos: Annotated[
        int,
        typer.Option(
            help="With --run: videos (MP4 and GIF) of the first K episodes, replayed from the record."
        ),
    ] = 0,
    video_dir: Annotated[
        Path, typer.Option(help="Where --videos writes: VIDEO_DIR/EVAL_RUN/episode-NNN.mp4.")
    ] = Path("outputs/videos"),
) -> None:
    """Evaluate an agent: SR, EL, SPL, SEL, curvature, invalid actions, action histogram."""
    api.check_videos(videos, run is not None, video_dir)
    if run is not None:
        store = api.open_registry(db)
        eval_id, summary = api.eval_run(run, store, domain, split, episodes, checkpoint, seed)
        for path in api.eval_videos(store, eval_id, videos, video_dir / eval_id):
            err.print(f"wrote {path}", markup=False)
        if as_json:
            sys.stdout.write(
                json.dumps({"run": run, "eval_run": eval_id, "split": split, "metrics": summary}) + "\n"
            )
        else:
            _metrics_table(summary, f"run {run} ({eval_id}) / {split}")
        return
    domain = domain or "pybullet-houses"
    with api.progress(err, enabled=not as_json) as bar:
        task: Any = bar.add_task("eval episodes", total=episodes)
        partial: api.EvalIncomplete | None = None
        try:
            result = api.evaluate(
                domain,
                agent,
                split,
                episodes,
                resolution,
                seed,
                on_episode=lambda i, r: bar.advance(task),
                goals=_goals(goals),
            )
        except api.EvalIncomplete as e:
            partial = e
    if (
        partial is not None
    ):  # the finished episodes first, then the one line naming the episode that failed (exit 2)
        if partial.summary is not None:
            if as_json:
                sys.stdout.write(
                    json.dumps(
                        {"incomplete": True, "failed_episode": partial.index, "metrics": partial.summary}
                    )
                    + "\n"
                )
            else:
                _metrics_table(
                    partial.summary,
                    f"{agent} on {domain} / {split}: the {partial.index} episodes before the failure",
                )
        _fail(str(partial))
    if as_json:
        sys.stdout.write(json.dumps(result.to_json()) + "\n")
        return
    _metrics_table(result.summary, f"{agent} on {domain} / {split}")


def _metrics_table(m: dict, title: str) -> None:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    rows = [
        ("episodes", f"{m['episodes']}"),
        ("SR", f"{m['success_rate']:.3f}"),
        ("EL", f"{m['episode_length']:.1f}"),
        ("SPL", f"{m['spl']:.3f}"),
        ("SEL", f"{m['sel']:.3f}"),
        ("Curvature", f"{m['curvature']:.3f}"),
        ("Invalid actions %", f"{m['invalid_action_pct']:.2f}"),
    ]
    rows += [(f"  {name}", f"{frac:.3f}") for name, frac in m["action_histogram"].items()]
    for row in rows:
        table.add_row(*row)
    out.print(table)


@command("render")
def render_cmd(
    out_dir: Annotated[
        Path, typer.Option("--out", help="Folder for frames/, frames.png, topdown.png, house.json.")
    ],
    domain: Domain = "pybullet-houses",
    house: HouseIndex = 0,
    split: Split = "val",
    agent: Annotated[str, typer.Option(help=f"Agent: {_or(api.AGENT_NAMES)}.")] = "expert",
    seed: Annotated[int, typer.Option(help="Episode seed (goal and start).")] = 0,
    resolution: Resolution = None,
    house_json: Annotated[
        Path | None, typer.Option(help="Render this house spec (JSON) instead of a generated one.")
    ] = None,
    goals: Goals = None,
    video: Annotated[
        bool,
        typer.Option(
            "--video", help="Also episode.mp4 and episode.gif: the view beside the map, step by step."
        ),
    ] = False,
) -> None:
    """Run one episode in a house and write its egocentric frames and a top-down map as PNG."""
    r = api.render(domain, out_dir, house, split, agent, resolution, seed, house_json, _goals(goals), video)
    rec = r.record
    out.print(f"goal {rec.goal}: {'success' if rec.success else 'failure'} in {rec.length} steps")
    out.print(f"wrote {len(r.frames)} frames to {r.out / 'frames'}, {r.strip}, {r.topdown}")
    if video:
        out.print(f"wrote {r.out / 'episode.mp4'} and {r.out / 'episode.gif'}", markup=False)


@command("house")
def house_cmd(
    out_file: Annotated[Path, typer.Option("--out", help="Where to write the house spec JSON.")],
    domain: Domain = "pybullet-houses",
    house: HouseIndex = 0,
    split: Split = "val",
) -> None:
    """Write a generated house's spec as JSON (the input `render --house-json` takes)."""
    path = api.export_house(domain, split, house, out_file)
    out.print(f"wrote {path}")


@command("gap")
def gap_cmd(
    out_file: Annotated[Path, typer.Option("--out", help="Where to write the PNG.")] = Path(
        "docs/domain-gap.png"
    ),
    category: Annotated[
        str, typer.Option(help="Goal category shown in both domains (a goal of both).")
    ] = "Sofa",
    resolution: Annotated[int, typer.Option(help="Frame size in pixels.")] = 128,
) -> None:
    """Picture the visual gap: the same goal category and a first view in both domains, side by side."""
    path = api.domain_gap(category, out_file, resolution=resolution)
    out.print(f"wrote {path}")


def _progress(total: int, done: int = 0) -> tuple[Progress | api.Lines, Any]:
    """Env steps of a training run: a bar with rate and ETA, or a line every 30 s without a terminal.
    `done`: the step a resume or branch starts from, not counted in the rate (nor in the ETA)."""
    bar = api.progress(err, enabled=MAIN_RANK, info=True)
    return bar, bar.add_task("train", total=total, completed=done, info="")


def _on_update(bar: Progress | api.Lines, task: Any) -> Callable[[Any], None]:
    def update(stats: Any) -> None:  # a transfer.learn.ppo.trainer.UpdateStats
        m = stats.metrics
        info = f"{stats.fps:.0f} steps/s  SR {m.get('train/success_rate', 0):.2f}  return {m.get('train/episode_return', 0):.2f}"
        bar.update(task, completed=stats.step, info=info)

    return update


@command("pretrain")
def pretrain_cmd(
    ctx: typer.Context,
    domain: Domain = "pybullet-houses",
    model: Annotated[
        str,
        typer.Option(
            help="; ".join(f"{k}: {name}" for k, (_, name) in api.MODELS.items())
            + " (the last four: the paper's ablations)."
        ),
    ] = "codebook",
    preset: Annotated[
        str | None,
        typer.Option(
            help="smoke (seconds), demo (minutes), bench (2M steps, with the learned recipe transfer/recipes/bench.toml), paper (documented only)."
        ),
    ] = None,
    config: Annotated[Path | None, typer.Option(help="A TOML, JSON or YAML config file.")] = None,
    sets: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a config key, e.g. --set ppo.lr=1e-4 (repeatable)."),
    ] = None,
    paper: Annotated[
        bool,
        typer.Option(
            "--paper", help="The paper's recipe: leave out the preset's learned recipe (bench has one)."
        ),
    ] = False,
    db: Db = DEFAULT_DB,
    nproc: Nproc = 1,
    device: Device = None,
    branch: Annotated[
        str | None,
        typer.Option(
            help="RUN[:STEP]: start from that pretrain run's checkpoint (weights, optimiser, counters), under this config; "
            "the new run's parent is RUN. For switches that act after STEP only, e.g. ppo.rl_lr after the warm-up, or ppo.lr."
        ),
    ] = None,
) -> None:
    """Pretrain an agent with PPO; prints the run id, then progress (steps/s, rolling SR, reward)."""
    cfg = api.resolve_config(
        domain, model, preset, config, [*(sets or []), *([f"run.device={device}"] if device else [])], paper
    )
    if nproc > 1 and not IN_RANK:
        api.check_scale_out(cfg, nproc)
        return _spawn(ctx, nproc, db)
    store = _main_registry(db)
    bar, task = _progress(cfg.ppo.total_steps, api.starting_step(store, branch=branch))
    with bar:
        run = api.pretrain(
            cfg,
            store,
            on_update=_on_update(bar, task),
            on_start=lambda r: out.print(f"run {r}"),
            branch=branch,
        )
    if store is None:
        return
    s = {r["id"]: r for r in api.list_runs(store)}[run]["summary"]
    out.print(
        f"run {run} finished: {s['steps']} steps, train SR {s.get('train/success_rate', 0):.3f}, val SR {s.get('val/success_rate', float('nan')):.3f} "
        f"(`transfer runs --json --db {db}` has every metric)",
        soft_wrap=True,
    )


@command("backbone")
def backbone_cmd(
    kind: Annotated[
        str, typer.Option(help="sem_cnn (the oracle map, distilled) or seg_cnn (goal-category cells).")
    ] = "sem_cnn",
    out_file: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Where to write the weights (.safetensors); default the shipped file the backbone loads.",
        ),
    ] = None,
    frames: Annotated[
        int | None,
        typer.Option(min=1, help="Training-split frames to fit on (default: sem_cnn 60000, seg_cnn 24000)."),
    ] = None,
    val_frames: Annotated[
        int, typer.Option(min=0, help="Val-split frames to score each epoch on (0: none).")
    ] = 2_000,
    epochs: Annotated[
        int | None, typer.Option(min=1, help="Passes over the frames (default: sem_cnn 10, seg_cnn 8).")
    ] = None,
    resolution: Annotated[
        int,
        typer.Option(min=16, max=1024, help="Frame size the backbone is made for (sem_cnn; seg_cnn: 64)."),
    ] = 64,
    seed: Annotated[int, typer.Option(min=0, help="Seeds houses, poses and the network.")] = 0,
    workers: Annotated[int, typer.Option(min=1, max=64, help="Processes rendering frames.")] = 2,
) -> None:
    """Pretrain a backbone on pybullet-houses training frames, from the simulator's own segmentation and depth (no download)."""
    shipped = api.backbone_weights(kind)  # refuses an unknown kind before anything else
    out_file = out_file or shipped
    if out_file.suffix != ".safetensors":
        _fail(
            f"--out {out_file}: the weights are written as safetensors; allowed: a path ending in .safetensors"
        )
    log = lambda s: err.print(s, markup=False, highlight=False)
    if kind == "sem_cnn":
        frames, epochs = frames or 60_000, epochs or 10
        # The provenance's command: every option spelt out, so running it again makes these weights again.
        command = (
            f"transfer backbone --kind sem_cnn --out {out_file} --frames {frames} --val-frames {val_frames} --epochs {epochs} "
            f"--resolution {resolution} --seed {seed} --workers {workers}"
        )
        meta = api.distill_backbone(
            out_file,
            frames=frames,
            val_frames=val_frames,
            epochs=epochs,
            resolution=resolution,
            seed=seed,
            workers=workers,
            command=command,
            log=log,
        )
    else:
        meta = api.pretrain_backbone(
            out_file,
            frames=frames or 24_000,
            val_frames=val_frames,
            epochs=epochs or 8,
            seed=seed,
            workers=workers,
            log=log,
        )
    last = meta["history"][-1]
    keys = ("val_goal_precision", "val_goal_recall") if kind == "sem_cnn" else ("val_precision", "val_recall")
    scores = f", val precision {last[keys[0]]:.3f}, recall {last[keys[1]]:.3f}" if keys[0] in last else ""
    out.print(
        f"wrote {out_file} ({meta['seconds']:.0f} s{scores}); use it with --set model.backbone={kind}",
        soft_wrap=True,
    )


@command("resume")
def resume_cmd(
    ctx: typer.Context,
    run: Annotated[str, typer.Argument(help="The run id.")],
    db: Db = DEFAULT_DB,
    nproc: Nproc = 1,
) -> None:
    """Continue a crashed or failed run from its last complete checkpoint (on any world size that divides its envs)."""
    if nproc > 1 and not IN_RANK:
        with api.open_registry(db) as checked:  # closed before the ranks open their own
            api.check_resume(run, checked, nproc)
        return _spawn(ctx, nproc, db, run)
    store = _main_registry(db)
    row = {r["id"]: r for r in api.list_runs(store)}.get(run) if store is not None else None
    bar, task = _progress(
        row["config"]["ppo"]["total_steps"] if row else 1, api.starting_step(store, run=run)
    )
    with bar:
        api.resume(run, store, on_update=_on_update(bar, task))
    if store is not None:
        out.print(f"run {run} finished")


@command("runs")
def runs_cmd(
    db: Db = DEFAULT_DB,
    kind: Annotated[
        str | None, typer.Option(help="Only runs of this kind: pretrain, adapt, eval, sweep-trial.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON list instead of a table.")] = False,
) -> None:
    """List the runs in the registry."""
    # `transfer runs` on a path with no registry lists nothing, and leaves no empty file behind
    rows = api.list_runs(api.open_registry(db), kind, checkpoints=as_json) if db.exists() else []
    if as_json:
        sys.stdout.write(json.dumps(rows, default=str) + "\n")
        return
    table = Table(title=str(db))
    for col in ("id", "kind", "parent", "status", "model", "steps", "SR", "started"):
        table.add_column(col, no_wrap=True)
    for r in rows:
        s, c = r.get("summary") or {}, r.get("config") or {}
        sr = s.get("val/success_rate", s.get("success_rate"))
        table.add_row(
            r["id"],
            r["kind"],
            r["parent"] or "",
            r["status"],
            str(c.get("model", {}).get("bottleneck", c.get("domain", ""))),
            str(s.get("steps", "")),
            "" if sr is None else f"{sr:.3f}",
            datetime.datetime.fromtimestamp(r["started"]).strftime("%m-%d %H:%M"),
        )
    out.print(table)


Sets = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config key, e.g. --set ppo.total_steps=20000 (repeatable)."),
]
Preset = Annotated[
    str | None, typer.Option(help=f"PPO and run settings of a preset: {', '.join(api.PRESET_NAMES)}.")
]
Freeze = Annotated[
    str,
    typer.Option(
        help=f"Groups kept frozen: comma list of {', '.join(api.GROUPS)}, or none (the paper's Entire Model)."
    ),
]
Unfreeze = Annotated[
    list[str] | None,
    typer.Option("--unfreeze", help="Finetune a group that is frozen by default (backbone)."),
]
Source = Annotated[
    str,
    typer.Option(
        "--from",
        help="A finished pretrain run (RUN or RUN:STEP) or a shipped agent (pretrained:NAME; `transfer shipped` lists them).",
    ),
]
AllowOracle = Annotated[
    bool,
    typer.Option(
        "--allow-oracle",
        help="Accept an agent pretrained on privileged perception (backbone semantic_oracle, a diagnostic).",
    ),
]


@command("adapt")
def adapt_cmd(
    ctx: typer.Context,
    source: Source,
    domain: Domain = "sapien-scenes",
    freeze: Freeze = "policy,codebook",
    unfreeze: Unfreeze = None,
    lr: Annotated[
        float | None, typer.Option(help="Adam learning rate (default: the source run's ppo.lr).")
    ] = None,
    preset: Preset = None,
    sets: Sets = None,
    seed: Annotated[
        int | None, typer.Option(help="Seed of the adaptation (default: the source run's).")
    ] = None,
    db: Db = DEFAULT_DB,
    nproc: Nproc = 1,
    device: Device = None,
    allow_oracle: AllowOracle = False,
) -> None:
    """Adapt a pretrained agent to another domain, finetuning only the unfrozen groups."""
    sets = [*(sets or []), *([f"run.device={device}"] if device else [])]
    request = api.AdaptRequest(
        source, domain, freeze, tuple(unfreeze or ()), lr, preset, tuple(sets), seed, allow_oracle
    )
    bar, task = _progress(1)

    def show(plan: Any) -> None:  # an api.AdaptPlan
        if MAIN_RANK:
            out.print(api.format_diff(plan.diff), markup=False, highlight=False, soft_wrap=True)
            out.print(
                f"frozen: {', '.join(plan.freeze.frozen) or 'none'}; trainable: {', '.join(plan.freeze.trainable)}"
            )
        bar.update(task, total=plan.cfg.ppo.total_steps)

    if nproc > 1 and not IN_RANK:
        with api.open_registry(db) as checked:  # every check before any rank starts
            api.check_scale_out(api.plan_adaptation(checked, request).cfg, nproc)
        return _spawn(ctx, nproc, db)
    store = _main_registry(db)
    with bar:
        run = api.adapt(
            store,
            request,
            on_plan=show,
            on_update=_on_update(bar, task),
            on_start=lambda r: out.print(f"run {r}"),
        )
    if store is None:
        return
    s = {r["id"]: r for r in api.list_runs(store)}[run]["summary"]
    out.print(
        f"run {run} finished: frozen tensors bit-identical: {s['adapt/frozen_identical']}; val SR {s.get('val/success_rate', float('nan')):.3f}",
        soft_wrap=True,
    )


@command("sweep")
def sweep_cmd(
    source: Source,
    domain: Domain = "sapien-scenes",
    freeze: Freeze = "policy,codebook",
    unfreeze: Unfreeze = None,
    lrs: Annotated[str, typer.Option(help="Comma list of learning rates.")] = "1e-4,2e-4,3e-4,4e-4",
    seeds: Annotated[str, typer.Option(help="Comma list of seeds.")] = "0,1,2",
    lr_seeds: Annotated[
        str | None,
        typer.Option(
            help="Comma list: choose the lr on these seeds only, then run the other --seeds at the chosen lr alone (default: every lr at every seed)."
        ),
    ] = None,
    jobs: Annotated[
        int, typer.Option(help="Trials run at once, each in its own process (the local backend's).")
    ] = 1,
    backend: Annotated[
        str,
        typer.Option(
            help="Where trials run: local (processes here) or ray (tasks on a Ray cluster; this process alone writes --db)."
        ),
    ] = "local",
    address: Annotated[
        str | None,
        typer.Option(
            help="--backend ray: the cluster's head, HOST:PORT as `ray start --head` printed it (default: a Ray instance started here)."
        ),
    ] = None,
    cpus_per_trial: Annotated[
        int, typer.Option(help="--backend ray: the CPUs each trial declares (and its torch threads).")
    ] = 1,
    preset: Preset = None,
    sets: Sets = None,
    val_episodes: Annotated[int, typer.Option(help="Val manifest episodes per trial (chooses the lr).")] = 20,
    test_episodes: Annotated[
        int, typer.Option(help="Test manifest episodes for the best lr and zero-shot.")
    ] = 50,
    db: Db = DEFAULT_DB,
    allow_oracle: AllowOracle = False,
) -> None:
    """Sweep adaptation learning rates over seeds; re-running the same command resumes it (on either backend)."""
    where = api.Backend(backend, address, cpus_per_trial)
    spec = api.SweepSpec(
        source,
        domain,
        freeze,
        api.parse_floats(lrs, "--lrs"),
        api.parse_ints(seeds, "--seeds"),
        unfreeze=tuple(unfreeze or ()),
        preset=preset,
        overrides=tuple(sets or ()),
        val_episodes=val_episodes,
        test_episodes=test_episodes,
        allow_oracle=allow_oracle,
        lr_seeds=api.parse_ints(lr_seeds, "--lr-seeds") if lr_seeds is not None else (),
    )
    bar = api.progress(err, info=True)
    task: Any = bar.add_task("sweep trials", total=spec.trial_count(), info="")
    stop = threading.Event()

    def watch(sweep: str) -> None:  # its own connection: trials may run in other processes
        store = api.open_registry(db)
        while not stop.wait(2.0):
            done, info = api.sweep_progress(store, sweep)
            bar.update(task, completed=done, info=info)

    def started(sweep: str, n: int) -> None:
        out.print(f"sweep {sweep}: {n} trials")
        threading.Thread(target=watch, args=(sweep,), daemon=True).start()

    try:
        with bar:
            result = api.sweep(api.open_registry(db), spec, jobs, on_sweep=started, backend=where)
            bar.update(task, completed=sum(t["status"] == "finished" for t in result.trials), info="")
    finally:
        stop.set()
    for t in result.trials:
        out.print(
            f"  lr {t['lr']:g} seed {t['seed']}: {t['status']}, val SR {t['val_sr']:.3f} SPL {t['val_spl']:.3f} (run {t['run']})"
        )
    out.print(
        f"sweep {result.sweep} {result.status}: best lr {result.best_lr:g} (on val SR); `transfer export --sweep {result.sweep}` prints the table"
    )


@command("ship")
def ship_cmd(
    run: Annotated[
        str,
        typer.Option(
            "--run", help="A finished pretrain run, RUN or RUN:STEP, with a val evaluation at that step."
        ),
    ],
    name: Annotated[str, typer.Option(help="The agent's name: `pretrained:NAME` then names it.")],
    out_dir: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="The folder of shipped agents (default: $TRANSFER_PRETRAINED if set, else the package's transfer/pretrained).",
        ),
    ] = None,
    replace: Annotated[
        bool, typer.Option("--replace", help="Overwrite a shipped agent of the same name.")
    ] = False,
    db: Db = DEFAULT_DB,
) -> None:
    """Write a run's checkpoint as a shipped agent, with its provenance (command, commit, env steps, val SR, sha256)."""
    prov, folder = api.ship(api.open_registry(db), run, name, out_dir, replace)
    out.print(
        f"pretrained:{prov.name} ({prov.model}, {prov.env_steps} env steps, val SR {prov.val.success_rate:.3f} on {prov.val.episodes} episodes) "
        f"written to {folder}; sha256 {prov.sha256}",
        soft_wrap=True,
    )
    if folder.parent.resolve() != api.shipped_root().resolve():
        out.print(
            f"it is outside the shipped agents' folder: set TRANSFER_PRETRAINED={folder.parent} for pretrained:{prov.name} to name it",
            soft_wrap=True,
        )


@command("pack")
def pack_cmd(
    out_dir: Annotated[Path, typer.Option("--out", help="The pack folder to write (must not exist).")],
    run: Annotated[
        str | None,
        typer.Option(
            "--run", help="A pretrain run, RUN or RUN:STEP (default: its newest checkpoint), of any status."
        ),
    ] = None,
    sweep: Annotated[
        str | None,
        typer.Option("--sweep", help="A sweep (finished or not), with the runs and evaluations behind it."),
    ] = None,
    db: Db = DEFAULT_DB,
) -> None:
    """Write a pretrain run (with its trainer state and lineage) or a sweep as a folder, to go on with it in another registry."""
    if (run is None) == (sweep is None):
        _fail("give one of --run RUN (a pretrain run) or --sweep SWEEP (an adaptation sweep)")
    store = api.open_registry(db)
    if sweep is not None:
        sweep_id, finished, carried, folder = api.pack_sweep(store, sweep, out_dir)
        what = f"sweep {sweep_id} ({finished} finished trials, {carried} checkpoints)"
    else:
        run_id, step, folder = api.pack(store, run or "", out_dir)
        what = f"run {run_id} at step {step}"
    size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
    out.print(
        f"{what} packed into {folder} ({size / 1e6:.1f} MB); elsewhere: transfer unpack {folder} --db DB",
        soft_wrap=True,
    )


@command("unpack")
def unpack_cmd(
    folder: Annotated[Path, typer.Argument(help="A folder written by `transfer pack`.")], db: Db = DEFAULT_DB
) -> None:
    """Import a pack into this registry, its runs under their own ids; then resume the run, or run the sweep's command again."""
    got = api.unpack(api.open_registry(db), folder)
    if got.sweep is not None:
        done = "is in" if got.written else "was already in"
        out.print(
            f"sweep {got.sweep} ({got.finished} finished trials) {done} {db}; the same `transfer sweep` command there runs what is left",
            soft_wrap=True,
        )
        return
    out.print(
        f"run {got.run} with its checkpoint at step {got.step} is in {db}; go on with `transfer resume {got.run}` or `transfer pretrain --branch {got.run}:{got.step}`",
        soft_wrap=True,
    )


@command("shipped")
def shipped_cmd() -> None:
    """List the shipped agents and their provenance; one that fails its checks says why."""
    agents = api.shipped_agents()
    if not agents:
        out.print("no shipped agents")
        return
    for name, prov, status in agents:
        if prov is None:
            out.print(f"{name}: {status}", soft_wrap=True, markup=False)
            continue
        v = prov.val
        out.print(
            f"{name}: {prov.model}, {prov.env_steps} env steps, val SR {v.success_rate:.3f} SPL {v.spl:.3f} on {v.episodes} episodes, "
            f"commit {prov.commit}, sha256 {prov.sha256[:12]}: ok",
            soft_wrap=True,
            markup=False,
        )


@command("export")
def export_cmd(
    sweep: Annotated[list[str] | None, typer.Option("--sweep", help="A finished sweep (repeatable).")] = None,
    runs: Annotated[
        list[str] | None, typer.Option("--runs", help="A finished eval run (repeatable).")
    ] = None,
    fmt: Annotated[str, typer.Option("--format", help=f"{_or(api.EXPORT_FORMATS)}.")] = "md",
    out_file: Annotated[
        Path | None, typer.Option("--out", help="Write to this file (atomically) instead of printing.")
    ] = None,
    by: Annotated[
        str | None, typer.Option("--by", help="goal: one row per goal category, each with its own intervals.")
    ] = None,
    db: Db = DEFAULT_DB,
    allow_oracle: AllowOracle = False,
) -> None:
    """The comparison table: SR, EL, SPL, SEL, invalid %, curvature, 95% bootstrap intervals, n."""
    api.check_export(fmt, by, out_file)  # the options first, then the registry
    text = api.export(
        api.open_registry(db, must_exist=True),
        list(sweep or []),
        list(runs or []),
        fmt,
        out_file,
        allow_oracle,
        by,
    )
    if out_file is None:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
    else:
        out.print(f"wrote {out_file}")


Agents = Annotated[
    str,
    typer.Option(
        "--agents",
        help="Comma list of agents: RUN, RUN:STEP or pretrained:NAME (`transfer shipped` lists them).",
    ),
]
AnalysisOut = Annotated[Path, typer.Option("--out", help="Folder for the outputs.")]


@command("probe")
def probe_cmd(
    agents: Agents = "pretrained:baseline-2m,pretrained:codebook-2m",
    domain: Domain = "pybullet-houses",
    split: Split = "val",
    frames: Annotated[
        int, typer.Option(help="Frames to collect (at least 64); the paper's 10k by default.")
    ] = 10_000,
    seed: Annotated[int, typer.Option(help="Seeds the episodes, the walks and the bootstrap.")] = 0,
    out_dir: AnalysisOut = Path("outputs/probe"),
    db: Db = DEFAULT_DB,
) -> None:
    """Linear probes of E and Ê (the paper's Table 4): object and goal presence, goal visibility, distance to goal."""
    bar = api.progress(err)
    task: Any = bar.add_task("probe fits", total=1)
    with bar:
        result, paths = api.probe(
            api.open_registry(db),
            agents,
            domain,
            split,
            frames,
            seed,
            out_dir,
            on_fit=lambda done, total: bar.update(task, completed=done, total=total),
        )
    sys.stdout.write((out_dir / "probe.md").read_text())
    for path in paths:
        out.print(f"wrote {path}")


@command("neighbours")
def neighbours_cmd(
    agents: Agents = "pretrained:baseline-2m,pretrained:codebook-2m",
    domain: Domain = "pybullet-houses",
    split: Split = "val",
    frames: Annotated[int, typer.Option(help="Frames to retrieve from (at least 64).")] = 4000,
    queries: Annotated[int, typer.Option(help="Query frames, half with the goal in view.")] = 6,
    k: Annotated[int, typer.Option("--k", help="Neighbours a query.")] = 5,
    seed: Annotated[int, typer.Option(help="Seeds the frames and the choice of queries.")] = 0,
    out_dir: AnalysisOut = Path("outputs/neighbours"),
    db: Db = DEFAULT_DB,
) -> None:
    """Nearest neighbours of query frames in each agent's GRU input, and of the most used codes in the code space."""
    for path in api.neighbours(
        api.open_registry(db), agents, domain, split, frames, queries, k, seed, out_dir
    ):
        out.print(f"wrote {path}")


@command("gradcam")
def gradcam_cmd(
    agents: Agents = "pretrained:baseline-2m,pretrained:codebook-2m",
    domain: Domain = "pybullet-houses",
    split: Split = "val",
    frames: Annotated[int, typer.Option(help="Frames to overlay, half with the goal in view.")] = 8,
    seed: Annotated[int, typer.Option(help="Seeds the frames' choice.")] = 0,
    out_dir: AnalysisOut = Path("outputs/gradcam"),
    db: Db = DEFAULT_DB,
) -> None:
    """XGradCAM on the last convolution before E, each agent's chosen action as the target, on the same frames."""
    out.print(f"wrote {api.gradcam(api.open_registry(db), agents, domain, split, frames, seed, out_dir)}")


@command("curve")
def curve_cmd(
    runs: Annotated[str, typer.Option("--runs", help="Comma list of run ids: pretrain or adapt runs.")],
    episodes: Annotated[int, typer.Option(help="Val episodes each checkpoint is scored on.")] = 50,
    every: Annotated[int, typer.Option(help="Score every k-th checkpoint.")] = 1,
    lineage: Annotated[
        bool,
        typer.Option("--lineage", help="Follow each run back through the runs it branched from: one curve."),
    ] = False,
    scored_only: Annotated[
        bool,
        typer.Option("--scored-only", help="Play no episode: only checkpoints already scored on --episodes."),
    ] = False,
    goal: Annotated[float | None, typer.Option(help="Draw this SR as a dashed line.")] = None,
    per_run: Annotated[
        bool, typer.Option("--per-run", help="One line per run, not the mean of an agent's seeds.")
    ] = False,
    out_path: Annotated[Path, typer.Option("--out", help="Writes OUT.png and OUT.json.")] = Path(
        "outputs/val-curve"
    ),
    db: Db = DEFAULT_DB,
) -> None:
    """Val SR and SPL against env steps: every checkpoint of each run scored on the val manifest
    (read back where already scored), one figure; the paper's convergence curve."""
    png, doc, drawn = api.curve(
        api.open_registry(db), runs, episodes, every, lineage, scored_only, goal, per_run, out_path
    )
    for c in drawn:
        if c.get("missing"):
            err.print(
                f"{c['run']}: {len(c['missing'])} checkpoint(s) unscored and no longer on disk, left out of the curve",
                markup=False,
            )
    out.print(f"wrote {png} and {doc}", markup=False)


@command("tensorboard")
def tensorboard_cmd(
    runs: Annotated[
        list[str] | None,
        typer.Argument(help="Pretrain or adapt run ids (see `transfer runs`).", show_default=False),
    ] = None,
    db: Db = DEFAULT_DB,
) -> None:
    """Write TensorBoard event files, from the registry, for runs that have none yet (runs made
    before their training wrote them); then `tensorboard --logdir` the registry's folder."""
    store = api.open_registry(db, must_exist=True)
    for run, folder, steps in api.tensorboard(store, runs or []):
        if folder is None:
            out.print(f"{run}: has event files already; left as they are", markup=False)
        else:
            out.print(f"{run}: {steps} steps written to {folder}", markup=False)
    out.print(f"see them with: tensorboard --logdir {Path(db).resolve().parent}", markup=False)


@command("report")
def report_cmd(
    sweep: Annotated[list[str], typer.Option("--sweep", help="A finished sweep (repeatable).")],
    out_dir: Annotated[
        Path, typer.Option("--out", help="Writes OUT/index.html and its files beside it.")
    ] = Path("outputs/report"),
    db: Db = DEFAULT_DB,
) -> None:
    """One self-contained page of an experiment: the table with paired differences, curves, maps,
    codebook diagnostics, a video per adapted agent, and the commands and commit behind them."""
    out.print(f"wrote {api.report(api.open_registry(db, must_exist=True), sweep, out_dir)}", markup=False)


@command("videos")
def videos_cmd(
    sweep: Annotated[list[str], typer.Option("--sweep", help="A finished sweep (repeatable).")],
    count: Annotated[int, typer.Option(help="Test episodes a sweep: its first K.")] = 1,
    out_dir: Annotated[Path, typer.Option("--out", help="Writes OUT/SWEEP/episode-NNN.mp4 and .gif.")] = Path(
        "outputs/videos"
    ),
    db: Db = DEFAULT_DB,
) -> None:
    """Episode videos of each sweep's adapted agent (its best lr's test evaluation), replayed from the
    registry: the view beside the map with the path so far and each action, as MP4 and GIF."""
    for path in api.sweep_videos(api.open_registry(db, must_exist=True), sweep, count, out_dir):
        out.print(f"wrote {path}", markup=False)


@command("plot")
def plot_cmd(
    sweep: Annotated[list[str], typer.Option("--sweep", help="A finished sweep (repeatable).")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the PNGs.")] = Path("outputs/plots"),
    db: Db = DEFAULT_DB,
) -> None:
    """PNGs: SR curves (pretraining, adaptation), code-usage heatmaps, top-down maps of each model."""
    if out_dir.exists() and not out_dir.is_dir():
        _fail(f"--out {out_dir} is a file; give a folder")
    paths = api.plot(api.open_registry(db, must_exist=True), list(sweep), out_dir)
    for name, path in paths.items():
        out.print(f"{name}: {path}")


@command("config-reference")
def config_reference_cmd(
    out_file: Annotated[
        Path | None, typer.Option("--out", help="Write to this file (atomically) instead of printing.")
    ] = None,
) -> None:
    """Every config key with its type, default and description (docs/config.md is this, generated)."""
    text = api.config_reference()
    if out_file is None:
        sys.stdout.write(text)
        return
    api.write_text(out_file, text)
    out.print(f"wrote {out_file}")


def main() -> None:
    """Console entry: usage errors (a bad option value, an unknown option) become one line, exit 2."""
    # typer vendors click; its public names are Exit, Abort and BadParameter, whose base
    # (UsageError, itself a ClickException) covers every usage error.
    usage_error: type[Exception] = typer.BadParameter.__mro__[1]
    try:
        code = app(standalone_mode=False)
    except typer.Exit as e:
        code = e.exit_code
    except typer.Abort:
        code = 130
    except usage_error as e:
        err.print(f"error: {e.format_message()}", markup=False, highlight=False)  # type: ignore[attr-defined]  # click's UsageError, reached through typer's BadParameter
        code = 2
    if IN_RANK:
        # A rank of a launch leaves without the interpreter's finalisation: there, gloo's C++
        # threads can still hold tensors and abort the process (SIGABRT, "terminate called
        # without an active exception") after the run was written finished; CI saw it once on a
        # resumed two-rank run. pytorch/pytorch PR 179291 describes the crash. Everything this
        # process owns is closed by then (registry rows committed, samplers joined, the process
        # group destroyed), so only the streams need flushing.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code or 0)
    raise SystemExit(code or 0)


if __name__ == "__main__":
    main()
