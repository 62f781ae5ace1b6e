"""How runs are named on the command line, in one place: `RUN`, `RUN:STEP` or `pretrained:NAME`
(an adaptation's source; transfer.runs.shipped), and `latest` or a step (`eval --checkpoint`);
and which runs may be a source at all.
Torch-free: these checks run before anything is loaded.
"""

from __future__ import annotations

from typing import Any

from transfer.config import is_oracle
from transfer.errors import UserError, capped
from transfer.runs.shipped import imported_provenance, resolve_shipped
from transfer.runs.store import RunStore


def split_ref(ref: str) -> tuple[str, str]:
    """`RUN:STEP` -> (RUN, "STEP"); `RUN` -> (RUN, "")."""
    run, _, step = ref.partition(":")
    return run, step


def run_of(ref: str) -> str:
    """The run id of `RUN` or `RUN:STEP`."""
    return split_ref(ref)[0]


def choose_checkpoint(store: RunStore, run: str, step: str, what: str) -> dict[str, Any]:
    """The checkpoint row of `run` at `step` ("" or "latest": its newest complete one);
    UserError prefixed by `what` (the flag or run that named it) listing the allowed steps."""
    cks = store.checkpoints(run)
    allowed = f"allowed: latest, {capped([c['step'] for c in cks])}" if cks else "allowed: latest"
    if step in ("", "latest"):
        chosen = store.latest_checkpoint(run)
        if chosen is None:
            raise UserError(f"{what}: no complete checkpoint")
        newest = cks[-1]
        if newest["step"] != chosen["step"]:
            # Never fall back silently: an evaluation or adaptation of an older step must be asked for.
            raise UserError(
                f"{what}: the newest checkpoint (step {newest['step']}) is incomplete or fails its sha256 check; "
                f"the newest complete one is step {chosen['step']}: name it to use it ({allowed})"
            )
        return chosen
    try:
        wanted = int(step)
    except ValueError:
        raise UserError(f"{what}: checkpoint {step!r} is not 'latest' or a step; {allowed}") from None
    chosen = next((c for c in cks if c["step"] == wanted), None)
    if chosen is None:
        raise UserError(f"{what}: no checkpoint at step {wanted}; {allowed}")
    return chosen


def source_checkpoint(
    store: RunStore, ref: str, flag: str = "--from"
) -> tuple[dict[str, Any], dict[str, Any]]:
    """`RUN`, `RUN:STEP` or `pretrained:NAME` -> (the run's row, its checkpoint row); a finished
    pretrain only. Errors name `flag` and the reference as the user gave it."""
    run, step = split_ref(resolve_shipped(store, ref))
    row = store.get(run)
    if row["kind"] != "pretrain" or row["status"] != "finished":
        raise UserError(
            f"{flag} {ref}: a {row['status']} {row['kind']} run; allowed: a finished pretrain run (see `transfer runs --kind pretrain`)"
        )
    return row, choose_checkpoint(store, run, step, f"{flag} {ref}")


def branch_checkpoint(
    store: RunStore, ref: str, model: dict[str, Any], total_steps: int, flag: str = "--branch"
) -> dict[str, Any]:
    """The checkpoint a new pretrain run starts from (`pretrain --branch RUN:STEP`): a pretrain run
    of any status, with the new run's model config (the weights must fit), and a step short of
    the new run's end. UserError naming `flag` and the reference otherwise."""
    run, step = split_ref(ref)
    row = store.get(run)
    if row["kind"] != "pretrain":
        raise UserError(
            f"{flag} {ref}: a {row['kind']} run; allowed: a pretrain run (see `transfer runs --kind pretrain`)"
        )
    if shipped := imported_provenance(row):
        # A shipped agent keeps its weights only: no optimiser, step counters or sampling state to go on with.
        raise UserError(
            f"{flag} {ref}: the imported shipped agent pretrained:{shipped['name']} has no trainer state to continue; allowed: a pretrain run trained in this registry"
        )
    theirs = row["config"]["model"]
    differ = sorted(k for k in set(theirs) | set(model) if theirs.get(k) != model.get(k))
    if differ:
        raise UserError(
            f"{flag} {ref}: its model config differs in {', '.join(differ)}; allowed: a run with this model config"
        )
    chosen = choose_checkpoint(store, run, step, f"{flag} {ref}")
    if chosen["step"] >= total_steps:
        raise UserError(
            f"{flag} {ref}: its checkpoint is at step {chosen['step']}, not short of ppo.total_steps={total_steps}"
        )
    return chosen


def branch_lineage(store: RunStore, run: str) -> list[tuple[dict[str, Any], int | None]]:
    """`run`'s row and those of the pretrain runs it was branched from (`pretrain --branch`),
    oldest first, each with the step of its checkpoint the next one began from (None for `run`).

    A branch records that step (`parent_step`). One made before it did is read from the
    registry: the parent's newest checkpoint before the branch's first logged step, which holds
    where it logs every update (`run.log_every=1`, every preset's) with the same rollout size.
    A branch with neither ends the chain: where it began is not known."""
    row = store.get(run)
    chain: list[tuple[dict[str, Any], int | None]] = [(row, None)]
    while row["kind"] == "pretrain" and row["parent"] is not None:
        parent = store.get(row["parent"])
        if parent["kind"] != "pretrain":
            break
        began = row.get("parent_step")
        if began is None:
            first = store.first_logged_step(row["id"])
            before = [
                c["step"] for c in store.checkpoints(parent["id"]) if first is not None and c["step"] < first
            ]
            if not before:
                break
            began = max(before)
        chain.insert(0, (parent, int(began)))
        row = parent
    return chain


def refuse_oracle(row: dict[str, Any], allow: bool, flag: str = "--allow-oracle") -> None:
    """A source that learnt on privileged perception is a diagnostic, not an agent to transfer: refused unless asked."""
    if is_oracle(row["config"]) and not allow:
        raise UserError(
            f"run {row['id']} was trained on privileged perception (backbone {row['config']['model']['backbone']}, a diagnostic); pass {flag} to use it anyway"
        )
