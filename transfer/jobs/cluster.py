"""`transfer sweep --backend ray`: a sweep's trials as Ray tasks, on however many nodes the cluster has.

SQLite's locking is not safe on a network file system, so the registry is never shared: the
process that runs `transfer sweep` (the head) is its only writer. It claims the pending trials in
its registry, as a local worker would, and submits one task each. A task gets the sweep's source
as bytes in Ray's object store (a sweep pack of no trial: the source run's rows and checkpoint,
or only its name where it is a shipped agent, which every node has installed), adapts into a
scratch registry on its own disk, and returns the trial as the bytes of a trial pack. The head
merges each in one transaction (transfer.runs.trial_packs).

A worker that dies (its process killed, its node lost) fails the task with a system error, which
Ray retries up to `max_retries` times; the retry starts the trial again from the seeded start, so a
finished trial is the same whichever attempt ran it. A trial's own exception is not retried: it
would fail the same way. Either way, a trial that did not come back is recorded crashed with its
error, and the same command runs it again, on either backend. So does a killed head: its claims
die with its pid (transfer.runs.sweeps.mark_dead). Choosing the lr, the later seeds and the
finalisation stay in transfer.jobs.sweep; only where trials run differs.
"""

from __future__ import annotations

import contextlib
import os
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

from transfer.errors import UserError
from transfer.jobs.trials import run_trial, spec_from_fields
from transfer.report.events import backfill
from transfer.requests import Backend, SweepSpec
from transfer.runs import sweeps
from transfer.runs.store import RunStore
from transfer.runs.sweep_packs import pack_sweep, unpack_sweep
from transfer.runs.trial_packs import bytes_folder, folder_bytes, merge_trial

EXTRA = "pip install 'transfer[ray]'"
CONNECT_TIMEOUT_S = 5.0
# (lr, seed, timings): seconds unpack_s, trial_s, pack_s on the worker, wait_s (submitted to returned)
# and merge_s on the head; the wall clock at submitted_at, began_at, ended_at, received_at; bytes back
OnTrial = Callable[[float, int, dict[str, float]], None]


def require_ray() -> ModuleType:
    """The `ray` module, or a one-line UserError naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise UserError(
            f"--backend ray needs Ray, which is not installed here; allowed: {EXTRA}, or --backend local"
        ) from None
    return ray


def check_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """A UserError unless something listens at `address` (HOST:PORT): Ray's own client retries an
    unreachable head for a minute and then prints pages; this says it in one line, first."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UserError(
            f"--address {address!r}: not HOST:PORT; allowed: the address `ray start --head` printed"
        )
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise UserError(
            f"--address {address}: no Ray head answers there ({e.strerror or type(e).__name__}); "
            "allowed: a running head's HOST:PORT (`ray start --head` prints it), or no --address for a Ray instance on this machine"
        ) from None


@contextlib.contextmanager
def session(backend: Backend) -> Iterator[ModuleType]:
    """Ray, connected to the backend's cluster (or to one started here, stopped afterwards)."""
    ray = require_ray()
    if backend.address is not None:
        check_address(backend.address)
    if ray.is_initialized():  # a caller's own connection (a benchmark, a notebook): theirs to close
        yield ray
        return
    if backend.address is not None:
        ray.init(address=backend.address, log_to_driver=False, logging_level="WARNING")
    else:
        # "local": a new instance even where RAY_ADDRESS or a `ray start` on this machine names one
        ray.init(
            address="local",
            num_cpus=os.cpu_count(),
            include_dashboard=False,
            log_to_driver=False,
            logging_level="WARNING",
        )
    try:
        yield ray
    finally:
        ray.shutdown()


def remote_trial(
    source: bytes, spec: dict[str, Any], sweep: str, lr: float, seed: int, threads: int
) -> tuple[bytes, dict[str, float]]:
    """A Ray task, on a worker node: trial (lr, seed) of `sweep` run in a scratch registry of its own,
    returned as a trial pack's bytes with the seconds each part took. Nothing here reads the head's disk."""
    began_at = time.time()  # wall clock, comparable with the head's on one machine only
    torch.set_num_threads(threads)  # the CPUs the task declared (Ray sets OMP_NUM_THREADS to match)
    with tempfile.TemporaryDirectory(prefix="transfer-trial-") as tmp:
        root = Path(tmp)
        began = time.perf_counter()
        with RunStore.open(root / "registry" / "runs.db") as scratch:  # closed: Ray reuses this process
            unpack_sweep(scratch, bytes_folder(source, root / "source"))
            sweeps.add_trials(scratch, sweep, (lr,), (seed,))
            if sweeps.claim_trial(scratch, sweep) != (lr, seed):
                raise RuntimeError(
                    f"the scratch registry's sweep {sweep} holds other trials than lr {lr:g} seed {seed}"
                )
            unpacked = time.perf_counter()
            run_trial(scratch, spec_from_fields(spec), sweep, lr, seed)  # its exception fails the task
            trained = time.perf_counter()
            pack_sweep(scratch, sweep, root / "back", only={(lr, seed)}, carry_source=False)
            blob = folder_bytes(root / "back")
            packed = time.perf_counter()
    return blob, {
        "unpack_s": unpacked - began,
        "trial_s": trained - unpacked,
        "pack_s": packed - trained,
        "began_at": began_at,
        "ended_at": time.time(),
    }


def _error(e: BaseException) -> str:
    """A failed task's error in one line: the trial's own exception, or what Ray says of a dead worker."""
    cause = getattr(e, "cause", None) or e
    text = f"{type(cause).__name__}: {cause}".strip()
    return next((line.strip() for line in text.splitlines() if line.strip()), type(cause).__name__)


def run_trials(
    ray: ModuleType,
    store: RunStore,
    spec: SweepSpec,
    sweep: str,
    backend: Backend,
    on_trial: OnTrial | None = None,
) -> None:
    """Claim every pending trial of `sweep`, run each as a Ray task, merge each result as it comes back.
    A trial that fails (in its task, or in its merge here) is recorded crashed with its error and the
    others go on; if this process stops early, the tasks still out are cancelled and their trials
    recorded crashed, so the same command runs them again."""
    if store.path is None:
        raise UserError(
            "--backend ray merges trials' checkpoints into the registry's folder; allowed: a registry file, not :memory:"
        )
    check_cpus(ray, backend)
    with tempfile.TemporaryDirectory(prefix="transfer-source-") as tmp:
        pack_sweep(store, sweep, Path(tmp) / "source", only=set())
        source = ray.put(folder_bytes(Path(tmp) / "source"))
    task = ray.remote(remote_trial).options(
        num_cpus=backend.cpus_per_trial, max_retries=backend.max_retries, retry_exceptions=False
    )
    fields = asdict(spec)
    pending: dict[Any, tuple[float, int, float]] = {}
    try:
        while (trial := sweeps.claim_trial(store, sweep)) is not None:
            ref = task.remote(source, fields, sweep, *trial, backend.cpus_per_trial)
            pending[ref] = (*trial, time.time())
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            lr, seed, submitted = pending.pop(ref)
            try:
                blob, timings = ray.get(ref)
                received = time.time()
                with tempfile.TemporaryDirectory(prefix="transfer-back-") as tmp:
                    run = merge_trial(store, sweep, lr, seed, bytes_folder(blob, Path(tmp) / "trial"))
                merged = time.time()
            except Exception as e:  # the trial's exception, its worker gone past max_retries, or its merge
                sweeps.crash_trial(store, sweep, lr, seed, _error(e))
                continue
            backfill(store, [run])  # the worker's TensorBoard view stayed on its disk: written here
            if on_trial:
                on_trial(
                    lr,
                    seed,
                    {
                        **timings,
                        "wait_s": received - submitted,
                        "merge_s": merged - received,
                        "bytes": float(len(blob)),
                        "submitted_at": submitted,
                        "received_at": received,
                    },
                )
    finally:
        for ref, (lr, seed, _) in pending.items():  # stopped early (Ctrl-C, an error here)
            ray.cancel(ref, force=True)
            sweeps.crash_trial(store, sweep, lr, seed, "the head stopped before the trial came back")


def check_cpus(ray: ModuleType, backend: Backend) -> None:
    """A UserError when no live node has the CPUs a trial declares: Ray would hold the task forever."""
    most = max((n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n["Alive"]), default=0.0)
    if most < 1:
        raise UserError(
            "--backend ray: no node of the cluster has a CPU to run trials on; allowed: a cluster with worker nodes (`ray start --address HEAD:PORT`)"
        )
    if backend.cpus_per_trial > most:
        raise UserError(
            f"--cpus-per-trial {backend.cpus_per_trial}: no node of the cluster has that many CPUs; allowed: 1 to {int(most)}"
        )
