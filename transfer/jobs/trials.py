"""One sweep trial: adapt at (lr, seed), score it on val, record both on the trial's row. Whichever
backend runs it (a local process, a Ray worker on another node), this is what runs."""

from __future__ import annotations

import time
from typing import Any

from transfer.jobs.adaptation import adapt, plan_adaptation
from transfer.requests import SweepSpec
from transfer.runs import sweeps
from transfer.runs.store import RunStore


def spec_from_fields(fields: dict[str, Any]) -> SweepSpec:
    """A SweepSpec from `dataclasses.asdict` of one, after a trip through pickling or JSON (lists back to
    the tuples the frozen spec holds)."""
    restored: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    return SweepSpec(**restored)


def run_trial(store: RunStore, spec: SweepSpec, sweep: str, lr: float, seed: int) -> None:
    """Adapt with (lr, seed), score the result on val, record both on the trial row (this process's claim)."""
    try:
        # The adapt run's own end-of-training evaluation is the trial's val score (its last checkpoint).
        overrides = [*spec.overrides, f"run.eval_episodes={spec.val_episodes}"]
        plan = plan_adaptation(store, spec.adapt_request(lr, seed, tuple(overrides)))
        run = adapt(plan, store, on_start=lambda r: sweeps.set_trial(store, sweep, lr, seed, {"run": r}))
        eval_id = store.get(run)["summary"]["val_eval"]
        summary = store.get(eval_id)["summary"]
    except Exception as e:
        sweeps.crash_trial(store, sweep, lr, seed, f"{type(e).__name__}: {e}".splitlines()[0])
        raise
    # One transaction: a trial is finished with its val score, or not finished at all.
    sweeps.set_trial(
        store,
        sweep,
        lr,
        seed,
        {
            "status": "finished",
            "ended": time.time(),
            "val_eval": eval_id,
            "val_sr": summary["success_rate"],
            "val_spl": summary["spl"],
        },
    )
