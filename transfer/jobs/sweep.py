"""`transfer sweep`: a learning-rate sweep of adaptation, as rows in the registry.

    sweeps(id, key, config) -- one per distinct command (the key hashes its settings)
    trials(sweep, lr, seed, status, run, val_eval, test_eval) -- one per (lr, seed)

Workers (processes) claim pending trials one at a time in a write transaction, so two workers,
or two sweeps on one file, never run a trial twice. A trial whose worker died is marked crashed
and rerun when the same command is run again; a finished trial is never rerun. When every
trial is done, one process (the finaliser, also claimed) picks the best learning rate on val SR
(SPL breaks ties), scores it on test, and scores the source agent zero-shot on test.

Where trials run is the backend's (`--backend`): local processes as above, or Ray tasks claimed
and merged by this process alone (transfer.jobs.cluster); the rest is the same for both.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace

import torch

from transfer.errors import UserError
from transfer.jobs import cluster
from transfer.jobs.adaptation import build_adapted, plan_adaptation
from transfer.jobs.evaluation import load_run_policy, record_eval, stored_eval
from transfer.jobs.trials import run_trial, spec_from_fields
from transfer.requests import Backend, SweepSpec
from transfer.runs import sweeps
from transfer.runs.refs import split_ref
from transfer.runs.shipped import resolve_shipped
from transfer.runs.store import RunStore

LOCAL = Backend()


@dataclass
class SweepResult:
    sweep: str
    best_lr: float | None
    trials: list[dict] = field(default_factory=list)
    zero_shot: list[str] = field(default_factory=list)  # eval run ids
    status: str = "running"


# -- registry rows (the SQL is transfer.runs.sweeps's) ----------------------------------------


def open_sweep(store: RunStore, spec: SweepSpec) -> str:
    """The sweep of this spec (created with its pending trials if new); crashed trials go back to pending.
    With `lr_seeds`, only the trials the lr is chosen on: the others wait for the choice."""
    return sweeps.open_sweep(store, spec.key(), asdict(spec), spec.lrs, spec.choice_seeds())


# -- trials ----------------------------------------------------------------------------------


def work(store: RunStore, spec: SweepSpec, sweep: str) -> int:
    """Claim and run trials until none is pending; returns how many this process ran."""
    done = 0
    while (trial := sweeps.claim_trial(store, sweep)) is not None:
        try:
            run_trial(store, spec, sweep, *trial)
        except Exception:
            pass
        done += 1
    return done


def trial_threads(jobs: int, cpus: int | None = None) -> int:
    """Torch intra-op threads for each of `jobs` trial processes: a share of the cores. Two trials
    with two threads each on this 2-core machine ran 5.7x slower than with one each (417 s against
    73 s for the same pair of PPO runs): oversubscribed threads wait on each other."""
    return max(1, (cpus if cpus is not None else os.cpu_count() or 1) // jobs)


def _worker(db: str, spec: dict, sweep: str, threads: int) -> None:
    """A trial process: its own connection to the registry file, opened once."""
    torch.set_num_threads(threads)
    work(RunStore.open(db), spec_from_fields(spec), sweep)


# -- the sweep -------------------------------------------------------------------------------


def best_lr(rows: list[dict]) -> float:
    """The learning rate with the highest mean val SR over seeds; mean val SPL breaks ties, then the smaller lr."""
    by_lr: dict[float, list[dict]] = {}
    for r in rows:
        by_lr.setdefault(r["lr"], []).append(r)
    # rounded: 0.1 + 0.2 ties 0.15 + 0.15
    score = {
        lr: (
            round(sum(t["val_sr"] for t in ts) / len(ts), 9),
            round(sum(t["val_spl"] for t in ts) / len(ts), 9),
            -lr,
        )
        for lr, ts in by_lr.items()
    }
    return max(score, key=score.__getitem__)


def chosen_lr(rows: list[dict], spec: SweepSpec) -> float:
    """The best lr on the seeds it is chosen on: the later seeds ran at that lr alone, so counting
    them would let an lr with one good seed beat the chosen one's three."""
    return best_lr([r for r in rows if r["seed"] in spec.choice_seeds()])


def finalise(store: RunStore, spec: SweepSpec, sweep: str) -> None:
    """Best lr on val; its trials and the zero-shot source on test (only what is not scored yet)."""
    rows = sweeps.trials(store, sweep)
    lr = chosen_lr(rows, spec)
    for t in (t for t in rows if t["lr"] == lr and t["test_eval"] is None):
        policy, cfg, step = load_run_policy(store, t["run"])
        eval_id, _ = record_eval(
            store,
            t["run"],
            step,
            policy,
            spec.domain,
            "test",
            spec.test_episodes,
            cfg.domain.resolution,
            t["seed"],
        )
        sweeps.set_test_eval(store, sweep, lr, t["seed"], eval_id)
    summary = sweeps.sweep_row(store, sweep)["summary"]
    zero = dict(summary.get("zero_shot", {}))
    source, step_text = split_ref(spec.source)
    missing = [seed for seed in spec.seeds if str(seed) not in zero]
    if missing:
        # once: every seed plays the same checkpoint
        policy, cfg, step = load_run_policy(store, source, step_text or "latest")
        for seed in missing:
            found = stored_eval(store, source, step, spec.domain, "test", spec.test_episodes, seed)
            if found is None:
                found, _ = record_eval(
                    store,
                    source,
                    step,
                    policy,
                    spec.domain,
                    "test",
                    spec.test_episodes,
                    cfg.domain.resolution,
                    seed,
                )
            zero[str(seed)] = found
            # after each: a kill here loses no finished evaluation
            sweeps.set_summary(store, sweep, {**summary, "zero_shot": zero})
    summary = {**summary, "zero_shot": zero, "val": {str(k): v for k, v in _val_means(rows, spec).items()}}
    sweeps.finish_sweep(store, sweep, lr, summary)


def _val_means(rows: list[dict], spec: SweepSpec) -> dict[float, dict[str, float]]:
    """Mean val SR and SPL per lr over the seeds the lr was chosen on (the numbers the choice saw)."""
    out: dict[float, dict[str, float]] = {}
    for lr in sorted({r["lr"] for r in rows}):
        ts = [r for r in rows if r["lr"] == lr and r["seed"] in spec.choice_seeds()]
        out[lr] = {
            "sr": sum(t["val_sr"] for t in ts) / len(ts),
            "spl": sum(t["val_spl"] for t in ts) / len(ts),
            "seeds": len(ts),
        }
    return out


def run_sweep(
    store: RunStore,
    spec: SweepSpec,
    jobs: int = 1,
    on_sweep=None,
    wait_s: float = 3600.0,
    backend: Backend = LOCAL,
    on_trial: cluster.OnTrial | None = None,
) -> SweepResult:
    """Create or resume the sweep, run its trials on `backend` (locally, `jobs` at a time), then
    finalise it here. `on_trial`: told each Ray trial's timings as it is merged."""
    if jobs < 1:
        raise UserError(f"--jobs must be at least 1, got {jobs}")
    if backend.name != "local" and jobs != 1:
        raise UserError(
            f"--jobs {jobs}: the local backend's; allowed: --jobs 1 with --backend {backend.name} "
            "(the cluster's CPUs and --cpus-per-trial set how many trials run at once)"
        )
    # Connected first: a missing Ray or an unreachable cluster leaves nothing written, not even
    # the import of a shipped source.
    with _runner(backend, jobs, on_trial) as run_trials:
        # A shipped agent's name becomes its run id here, so the sweep's key, its trials and the
        # table all name the run (and a rerun of the same command finds the same sweep).
        spec = replace(spec, source=resolve_shipped(store, spec.source))
        # bad input (and a checkpoint of another architecture) fails here
        build_adapted(plan_adaptation(store, spec.adapt_request(spec.lrs[0])))
        sweep = open_sweep(store, spec)
        if on_sweep:
            on_sweep(sweep)
        run_trials(store, spec, sweep)
        if spec.later_seeds():
            # The lr is chosen once every trial it is chosen on is done; then the later seeds run at it.
            # Two processes on one sweep add the same rows (the insert ignores the second).
            sweeps.add_trials(
                store, sweep, (chosen_lr(_settled(store, sweep, wait_s), spec),), spec.later_seeds()
            )
            run_trials(store, spec, sweep)
    return _finish(store, spec, sweep, wait_s)


RunTrials = Callable[[RunStore, SweepSpec, str], None]


@contextlib.contextmanager
def _runner(backend: Backend, jobs: int, on_trial: cluster.OnTrial | None) -> Iterator[RunTrials]:
    """What runs a sweep's pending trials: local processes, or tasks on the Ray cluster it connects to."""
    if backend.name == "local":
        yield lambda store, spec, sweep: run_trials(store, spec, sweep, jobs)
        return
    with cluster.session(backend) as ray:
        yield lambda store, spec, sweep: cluster.run_trials(ray, store, spec, sweep, backend, on_trial)


def run_trials(store: RunStore, spec: SweepSpec, sweep: str, jobs: int) -> None:
    """Run the pending trials, `jobs` processes at a time (1: in this process); each process opens the
    registry file for itself (a connection is not shared across processes)."""
    if jobs == 1:
        work(store, spec, sweep)
        return
    if store.path is None:
        raise UserError(
            "--jobs above 1 shares the registry between processes; allowed: a registry file, not :memory:"
        )
    ctx = mp.get_context("spawn")
    procs = [
        ctx.Process(target=_worker, args=(str(store.path), asdict(spec), sweep, trial_threads(jobs)))
        for _ in range(jobs)
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join()


def _settled(store: RunStore, sweep: str, wait_s: float) -> list[dict]:
    """The sweep's trials once none is pending or running; a crashed one fails the sweep."""
    deadline = time.time() + wait_s
    while True:
        sweeps.mark_dead(store, sweep)
        rows = sweeps.trials(store, sweep)
        open_ = [r for r in rows if r["status"] in ("pending", "running")]
        crashed = [r for r in rows if r["status"] == "crashed"]
        if crashed and not open_:
            sweeps.fail_sweep(store, sweep)
            first = crashed[0]
            raise UserError(
                f"sweep {sweep}: {len(crashed)} trial(s) crashed (lr {first['lr']:g}, seed {first['seed']}: {first['error']}); "
                "run the same command again to rerun them"
            )
        if not open_:
            return rows
        if time.time() > deadline:
            raise UserError(f"sweep {sweep}: other processes still hold trials after {wait_s:.0f} s")
        time.sleep(0.5)


def _finish(store: RunStore, spec: SweepSpec, sweep: str, wait_s: float) -> SweepResult:
    deadline = time.time() + wait_s
    while True:
        _settled(store, sweep, max(0.0, deadline - time.time()))
        if sweeps.sweep_row(store, sweep)["status"] == "finished":
            break
        if sweeps.claim_finaliser(store, sweep):
            finalise(store, spec, sweep)
            break
        if time.time() > deadline:
            raise UserError(f"sweep {sweep}: another process is still finalising it after {wait_s:.0f} s")
        time.sleep(0.5)
    row = sweeps.sweep_row(store, sweep)
    return SweepResult(
        sweep,
        row["best_lr"],
        sweeps.trials(store, sweep),
        list(row["summary"].get("zero_shot", {}).values()),
        row["status"],
    )
