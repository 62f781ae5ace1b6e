"""The one module the CLI calls: every command is one function here (or imported here by name).

Library code below never prints or exits. Modules that import torch (training, evaluation of a
trained run, adaptation, sweeps, launching ranks, backbone pretraining) are imported inside the
functions that use them, so that the commands which never train (`runs`, `eval --agent`,
`render`, `house`, `gap`, `export`, `plot`) start without torch's ~2 s import; a test checks.
These in-function imports point down the layers like the others: none dodges a cycle.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from adapters.diff import format_diff
from domains.registry import DOMAINS, DomainError, check_split, domain_spec
from transfer.config import DEFAULT_WEIGHTS, MODELS, PRESETS, Config
from transfer.errors import EvalIncomplete, RanksFailed, RunInterrupted, UserError
from transfer.io import atomic_write_bytes
from transfer.jobs.agents import AGENTS
from transfer.jobs.episodes import EvalResult, evaluate
from transfer.jobs.experiments import check_export, export, plot
from transfer.jobs.render import RenderResult, check_out, domain_gap, export_house, load_house, render
from transfer.report.progress import Lines, progress
from transfer.report.table import FORMATS
from transfer.requests import GROUPS, AdaptRequest, Backend, SweepSpec, parse_floats, parse_ints
from transfer.runs import packs, sweep_packs
from transfer.runs.shipped import PREFIX, Provenance, read_shipped, shipped_names, shipped_root
from transfer.runs.store import RunStore, unreadable_registry

if TYPE_CHECKING:
    from transfer.jobs.adaptation import AdaptPlan
    from transfer.jobs.sweep import SweepResult
    from transfer.jobs.training import OnUpdate

# The CLI's help lists, from their sources (the CLI imports this module alone).
DOMAIN_NAMES: tuple[str, ...] = tuple(DOMAINS)
PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)
AGENT_NAMES: tuple[str, ...] = tuple(AGENTS)
EXPORT_FORMATS: tuple[str, ...] = tuple(FORMATS)

__all__ = [
    "Lines",
    "progress",
    "AGENT_NAMES",
    "DOMAIN_NAMES",
    "EXPORT_FORMATS",
    "GROUPS",
    "MODELS",
    "PRESET_NAMES",
    "AdaptRequest",
    "Backend",
    "SweepSpec",
    "parse_floats",
    "parse_ints",
    "EvalIncomplete",
    "EvalResult",
    "RanksFailed",
    "RunInterrupted",
    "UserError",
    "adapt",
    "backbone_weights",
    "check_resume",
    "check_scale_out",
    "config_reference",
    "curve",
    "distill_backbone",
    "RenderResult",
    "RunStore",
    "check_out",
    "check_export",
    "domain_gap",
    "eval_run",
    "evaluate",
    "export",
    "export_house",
    "load_house",
    "format_diff",
    "list_runs",
    "open_registry",
    "plan_adaptation",
    "plot",
    "pretrain",
    "pretrain_backbone",
    "render",
    "resolve_config",
    "resume",
    "ship",
    "shipped_agents",
    "shipped_root",
    "spawn",
    "sweep",
    "unreadable_registry",
    "write_text",
]


def config_reference() -> str:
    """docs/config.md's text, from the config's field descriptions."""
    from transfer.report.config_reference import reference

    return reference()


def write_text(path: Path, text: str) -> None:
    """Write a text output atomically (a reader never sees half of it)."""
    atomic_write_bytes(Path(path), text.encode())


def open_registry(db: Path, must_exist: bool = False) -> RunStore:
    """The registry a command works on, opened once and passed to every job it runs (created if new,
    unless `must_exist`: the commands that only read it say so instead of making an empty one)."""
    if must_exist and not Path(db).exists():
        raise UserError(f"no registry at {db}; run `transfer pretrain` first or pass --db")
    return RunStore.open(db)


def list_runs(store: RunStore, kind: str | None = None, checkpoints: bool = False) -> list[dict]:
    """Every run in the registry, crashed ones marked as such; with each run's checkpoints if asked."""
    rows = store.list_runs(kind)
    if checkpoints:
        for r in rows:
            r["checkpoints"] = [{"step": c["step"], "path": c["path"]} for c in store.checkpoints(r["id"])]
    return rows


# -- training (torch) ---------------------------------------------------------------------------


def resolve_config(
    domain: str,
    model: str,
    preset: str | None,
    config_path: Path | None,
    overrides: list[str],
    paper: bool = False,
) -> Config:
    """A pretrain run's config from the CLI's model name, preset (with its learned recipe unless
    `paper`), file and `--set` overrides."""
    from transfer.jobs import training

    return training.resolve_config(domain, model, preset, config_path, overrides, paper)


def check_scale_out(cfg: Config, world: int | None = None) -> None:
    """Fail before any rank starts if `world` ranks cannot run this config."""
    from transfer.jobs import training

    training.check_scale_out(cfg, world)


def check_resume(run: str, store: RunStore, world: int | None = None) -> None:
    """Fail before any rank starts if `run` cannot be resumed on `world` ranks."""
    from transfer.jobs import training

    training.check_resume(run, store, world)


def pretrain(
    cfg: Config,
    store: RunStore | None,
    on_update: OnUpdate | None = None,
    on_start: Callable[[str], None] | None = None,
    branch: str | None = None,
) -> str:
    """Train a new pretrain run (from another's checkpoint with `branch`, RUN[:STEP]); returns its id.
    `store`: None on ranks other than 0 (the registry is rank 0's)."""
    from transfer.jobs import training

    return training.pretrain(cfg, store, on_update, on_start, branch)


def starting_step(store: RunStore | None, run: str | None = None, branch: str | None = None) -> int:
    """The env step a resume of `run`, or a pretrain branched at `branch` (RUN[:STEP]), starts from:
    what its progress line counts from. 0 off rank 0, for a new run, or where the reference is bad
    (the job itself then says why, in one line)."""
    from transfer.runs.refs import choose_checkpoint, split_ref

    if store is None or (run is None and branch is None):
        return 0
    try:
        if run is not None:
            found = store.latest_checkpoint(run)
            return int(found["step"]) if found else 0
        ref, step = split_ref(branch or "")
        return int(choose_checkpoint(store, ref, step, "--branch")["step"])
    except UserError:
        return 0


def resume(run: str, store: RunStore | None, on_update: OnUpdate | None = None) -> str:
    """Continue a crashed or failed run from its newest complete checkpoint (`store`: None off rank 0)."""
    from transfer.jobs import training

    return training.resume(run, store, on_update)


def eval_run(
    run: str,
    store: RunStore,
    domain: str | None,
    split: str,
    episodes: int,
    checkpoint: str = "latest",
    seed: int = 0,
) -> tuple[str, dict]:
    """`transfer eval --run`: a run's checkpoint on manifest episodes, recorded as an eval run."""
    from transfer.jobs import evaluation

    return evaluation.eval_run(run, store, domain, split, episodes, checkpoint, seed)


def check_videos(count: int, with_run: bool, out_dir: Path) -> None:
    """`eval --videos K`: K >= 0, only of a recorded evaluation (the videos replay its record), and
    a folder to write them to; checked before anything is played."""
    from transfer.jobs.videos import check_videos as check

    check(count)
    if count and not with_run:
        raise UserError(
            "--videos replays a recorded evaluation; allowed: with --run (or use `transfer render --video`)"
        )
    if count:
        check_out(Path(out_dir), folder=True)


def eval_videos(store: RunStore, eval_run: str, count: int, out_dir: Path) -> list[Path]:
    """Videos of an eval run's first `count` episodes, at the resolution its agent played."""
    from transfer.jobs import videos

    scored = store.get(store.get(eval_run)["config"]["run"])
    return videos.eval_videos(store, eval_run, count, out_dir, int(scored["config"]["domain"]["resolution"]))


def sweep_videos(store: RunStore, sweeps: list[str], count: int, out_dir: Path) -> list[Path]:
    """`transfer videos`: each finished sweep's adapted agent (best lr) on its first test episodes."""
    from transfer.jobs import videos

    if not sweeps:
        raise UserError("no sweep given; allowed: --sweep SWEEP (repeatable; see `transfer runs`)")
    check_out(Path(out_dir), folder=True)
    return videos.sweep_videos(store, sweeps, count, out_dir)


def report(store: RunStore, sweeps: list[str], out: Path) -> Path:
    """`transfer report`: one page (OUT/index.html) of the sweeps' table, curves, videos and commands."""
    from transfer.jobs import sharing

    return sharing.report(store, sweeps, out)


def spawn(argv: list[str], nproc: int) -> None:
    """Run this CLI command as `nproc` local ranks (torch's elastic launcher); RanksFailed if one fails."""
    from transfer.jobs import launch

    launch.spawn(argv, nproc)


# -- adaptation and sweeps (torch) --------------------------------------------------------------


def plan_adaptation(store: RunStore, request: AdaptRequest) -> AdaptPlan:
    """Every check of `transfer adapt`, before anything is written."""
    from transfer.jobs import adaptation

    return adaptation.plan_adaptation(store, request)


def adapt(
    store: RunStore | None,
    request: AdaptRequest,
    on_plan: Callable[[AdaptPlan], None] | None = None,
    on_update: OnUpdate | None = None,
    on_start: Callable[[str], None] | None = None,
) -> str:
    """`transfer adapt` on this process's rank(s): plan, train, check the frozen tensors; returns the run id."""
    from transfer.jobs import launch

    return launch.adapt(store, request, on_plan, on_update, on_start)


def sweep(
    store: RunStore,
    spec: SweepSpec,
    jobs: int = 1,
    on_sweep: Callable[[str, int], None] | None = None,
    backend: Backend | None = None,
) -> SweepResult:
    """`transfer sweep`: create or resume the sweep of these settings, run its trials (on `backend`:
    local processes by default), finalise it; `on_sweep(id, trials)` is told the sweep first."""
    from transfer.jobs import sweep as sw

    return sw.run_sweep(
        store,
        spec,
        jobs,
        on_sweep=(lambda s: on_sweep(s, spec.trial_count())) if on_sweep else None,
        backend=backend or Backend(),
    )


def sweep_progress(store: RunStore, sweep: str) -> tuple[int, str]:
    """(trials finished, what the running ones are at), read from the registry: what a sweep's
    progress line shows, whichever process runs its trials."""
    from transfer.runs import sweeps

    rows = sweeps.trials(store, sweep)
    running = []
    for t in rows:
        if t["status"] == "running" and t["run"]:
            step = store.db.execute("SELECT MAX(step) FROM metrics WHERE run = ?", [t["run"]]).fetchone()[0]
            running.append(f"lr {t['lr']:g} seed {t['seed']} at step {step or 0:,}")
    done = sum(t["status"] == "finished" for t in rows)
    if rows and done == len(rows) and sweeps.sweep_row(store, sweep)["status"] != "finished":
        return done, "finalising: the zero-shot and test evaluations"
    return done, "; ".join(running)


# -- val curves (torch) ---------------------------------------------------------------------------


def curve(
    store: RunStore,
    runs: str,
    episodes: int,
    every: int,
    follow: bool,
    scored_only: bool,
    goal: float | None,
    per_run: bool,
    out: Path,
) -> tuple[Path, Path, list[dict]]:
    """`transfer curve`: each run's checkpoints scored on `episodes` val episodes (read back where
    already scored), drawn as one figure; writes OUT.png and OUT.json, returns them and the curves."""
    from transfer.jobs import curves as jobs_curves
    from transfer.report.curves import plot_curves

    refs = [r.strip() for r in runs.split(",") if r.strip()]
    if not refs:
        raise UserError("--runs is empty; allowed: a comma list of run ids (see `transfer runs`)")
    if episodes < 1 or every < 1:
        raise UserError(f"--episodes and --every must be at least 1, got {episodes} and {every}")
    check_out(Path(out).with_suffix(".png"), folder=False)
    drawn = [jobs_curves.curve(store, ref, episodes, every, follow, scored_only) for ref in refs]
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    png = plot_curves(drawn, Path(out).with_suffix(".png"), goal, per_run)
    doc = Path(out).with_suffix(".json")
    atomic_write_bytes(doc, json.dumps({"png": str(png), "curves": drawn}, indent=1).encode())
    return png, doc, drawn


def tensorboard(store: RunStore, runs: list[str]) -> list[tuple[str, Path | None, int]]:
    """`transfer tensorboard RUN...`: TensorBoard event files from the registry for runs that have none."""
    from transfer.report.events import backfill

    if not runs:
        raise UserError("no run given; allowed: one or more pretrain or adapt run ids (see `transfer runs`)")
    return backfill(store, runs)


# -- representation analyses (torch) -------------------------------------------------------------


def _analysis_target(domain: str, split: str, out: Path, agents: str) -> list[str]:
    """The agent references of an analysis, with the domain, split and `--out` checked first."""
    check_out(Path(out), folder=True)
    try:
        check_split(domain_spec(domain), split)
    except DomainError as e:
        raise UserError(str(e)) from None
    refs = [a.strip() for a in agents.split(",") if a.strip()]
    return refs


def probe(
    store: RunStore,
    agents: str,
    domain: str,
    split: str,
    frames: int,
    seed: int,
    out: Path,
    on_fit: Callable[[int, int], None] | None = None,
) -> tuple[dict, list[Path]]:
    """`transfer probe`: the paper's four linear probes of each agent's E and Ê; the table as md, LaTeX and JSON under `out`."""
    from transfer.analysis import jobs

    refs = _analysis_target(domain, split, out, agents)
    result = jobs.probe_agents(store, refs, domain, split, frames, seed, on_fit)
    return result, jobs.write_probe_table(result, out)


def neighbours(
    store: RunStore,
    agents: str,
    domain: str,
    split: str,
    frames: int,
    queries: int,
    k: int,
    seed: int,
    out: Path,
) -> list[Path]:
    """`transfer neighbours`: nearest-neighbour grids in each agent's GRU input, and codes as queries."""
    from transfer.analysis import jobs

    refs = _analysis_target(domain, split, out, agents)
    return jobs.neighbour_grids(store, refs, domain, split, frames, queries, k, seed, out)


def gradcam(store: RunStore, agents: str, domain: str, split: str, frames: int, seed: int, out: Path) -> Path:
    """`transfer gradcam`: XGradCAM overlays of each agent's chosen action on the same frames."""
    from transfer.analysis import jobs

    refs = _analysis_target(domain, split, out, agents)
    return jobs.gradcam_overlays(store, refs, domain, split, frames, seed, out)


# -- shipped agents -----------------------------------------------------------------------------


def ship(
    store: RunStore, run: str, name: str, out: Path | None = None, replace: bool = False
) -> tuple[Provenance, Path]:
    """`transfer ship`: a finished pretrain run's checkpoint as the shipped agent `pretrained:NAME`."""
    from transfer.jobs import shipping

    return shipping.ship_run(store, run, name, out, replace)


def shipped_agents() -> list[tuple[str, Provenance | None, str]]:
    """Each shipped agent: (`pretrained:NAME`, its provenance, "ok") or (name, None, why it is refused)."""
    found: list[tuple[str, Provenance | None, str]] = []
    for name in shipped_names():
        try:
            found.append((PREFIX + name, read_shipped(PREFIX + name)[0], "ok"))
        except UserError as e:
            found.append((PREFIX + name, None, str(e)))
    return found


def pack(store: RunStore, run: str, out: Path) -> tuple[str, int, Path]:
    """`transfer pack`: a pretrain run's checkpoint, trainer state and lineage as a folder another registry imports."""
    return packs.pack_run(store, run, out)


def pack_sweep(store: RunStore, sweep: str, out: Path) -> tuple[str, int, int, Path]:
    """`transfer pack --sweep`: a sweep's rows, and the checkpoints its unfinished work needs, as a folder another registry imports."""
    return sweep_packs.pack_sweep(store, sweep, out)


@dataclass(frozen=True)
class Unpacked:
    """What `transfer unpack` brought in: a pretrain run at a step, or a sweep with its finished trials."""

    run: str | None = None
    step: int | None = None
    sweep: str | None = None
    finished: int = 0
    written: bool = True


def unpack(store: RunStore, folder: Path) -> Unpacked:
    """`transfer unpack`: a pack's rows and checkpoints into this registry, under their own ids."""
    if sweep_packs.is_sweep_pack(folder):
        sweep, finished, written = sweep_packs.unpack_sweep(store, folder)
        return Unpacked(sweep=sweep, finished=finished, written=written)
    run, step = packs.unpack(store, folder)
    return Unpacked(run=run, step=step)


# -- backbones ----------------------------------------------------------------------------------

BACKBONE_KINDS = tuple(DEFAULT_WEIGHTS)


def backbone_weights(kind: str) -> Path:
    """The shipped weights file a pretrained backbone kind loads (and `transfer backbone` writes by default)."""
    if kind not in DEFAULT_WEIGHTS:
        raise UserError(f"unknown --kind {kind!r}; allowed: {', '.join(BACKBONE_KINDS)}")
    return DEFAULT_WEIGHTS[kind]


def pretrain_backbone(out: Path, **kw: Any) -> dict:
    """seg_cnn from the simulator's segmentation; fails on a bad `out` before minutes of rendering."""
    from transfer.jobs import visual_pretraining

    check_out(Path(out), folder=False)
    return visual_pretraining.pretrain_backbone(Path(out), **kw)


def distill_backbone(out: Path, **kw: Any) -> dict:
    """sem_cnn, the oracle distilled; fails on a bad `out` before minutes of rendering."""
    from transfer.jobs import distill

    check_out(Path(out), folder=False)
    return distill.distill_backbone(Path(out), **kw)
