"""Running a command on several ranks: `--nproc N` is torchrun on this machine, with the same engine.

`spawn` starts N copies of the same `transfer ...` command under torch's elastic agent
(`torch.distributed.launcher.api.elastic_launch`, what `torchrun` runs), rendezvous on
127.0.0.1 with a free port. Each copy sees torchrun's variables (RANK, WORLD_SIZE, LOCAL_RANK,
MASTER_ADDR, MASTER_PORT) and runs as a rank; under an external `torchrun` the copies are
torchrun's and nothing here is involved. A rank that dies makes the agent stop the others;
`spawn` then raises `RanksFailed`.

`adapt` is the rank-aware wrapper of transfer.jobs.adaptation: rank 0 alone plans (it reads the
registry) and hands the plan to the others.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import uuid
from collections.abc import Callable, Iterator

from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
from torch.distributed.launcher.api import LaunchConfig, elastic_launch

from transfer.errors import RankFailure, RanksFailed, UserError
from transfer.jobs import training
from transfer.jobs.adaptation import adapt as adapt_run
from transfer.jobs.adaptation import build_adapted, plan_adaptation
from transfer.learn.ppo import distributed
from transfer.requests import AdaptRequest
from transfer.runs.store import RunStore


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _env(**values: str) -> Iterator[None]:
    """Variables the ranks inherit (unless already set), restored afterwards."""
    old = {k: os.environ.get(k) for k in values}
    for k, v in values.items():
        os.environ.setdefault(k, v)
    try:
        yield
    finally:
        for k, before in old.items():
            if before is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = before


def spawn(argv: list[str], nproc: int) -> None:
    """Run `python -m cli ARGV` as `nproc` local ranks; returns when all exit 0, else raises RanksFailed."""
    if nproc < 1:
        raise UserError(f"--nproc {nproc}: allowed: 1 or more")
    # its notes; a failure comes back as RanksFailed
    logging.getLogger("torch.distributed.elastic").setLevel(logging.CRITICAL)
    config = LaunchConfig(
        min_nodes=1,
        max_nodes=1,
        nproc_per_node=nproc,
        run_id=f"transfer-{uuid.uuid4().hex[:8]}",
        rdzv_backend="c10d",
        rdzv_endpoint=f"127.0.0.1:{free_port()}",
        local_addr="127.0.0.1",
        max_restarts=0,
        monitor_interval=0.2,
    )
    # torchrun's rule: one intra-op thread per rank unless asked otherwise (ranks share the cores).
    threads = str(max(1, (os.cpu_count() or 1) // nproc))
    try:
        with _env(OMP_NUM_THREADS=threads):
            elastic_launch(config, sys.executable)("-m", "cli", *argv)
    except ChildFailedError as e:
        raise RanksFailed(
            [
                RankFailure(r, f.pid, f.exitcode, f.signal_name() if f.exitcode < 0 else None)
                for r, f in sorted(e.failures.items())
            ]
        ) from None


def adapt(
    store: RunStore | None,
    request: AdaptRequest,
    on_plan: Callable | None = None,
    on_update: Callable | None = None,
    on_start: Callable[[str], None] | None = None,
) -> str:
    """`transfer adapt` on every rank alike: rank 0 plans (reads the registry), all train, rank 0 writes.
    `store`: the registry, on rank 0 (the others pass None)."""
    try:
        distributed.setup()
        plan = error = None
        if distributed.is_main():
            try:
                plan = plan_adaptation(training.main_store(store), request)
                training.check_scale_out(plan.cfg)
            except UserError as e:
                error = str(e)
        plan, error = distributed.broadcast_object((plan, error))
        if error:
            raise UserError(error)
        distributed.setup(plan.cfg.run.dist_timeout_s, plan.cfg.run.device)
        if on_plan:
            on_plan(plan)
        if distributed.is_main() and store is not None:
            return adapt_run(plan, store, on_update=on_update, on_start=on_start)
        # the same weights and freezing as rank 0's; the frozen check is rank 0's
        policy, _ = build_adapted(plan)
        # rank 0 writes
        return training.train_run(
            store=None, run=None, cfg=plan.cfg, policy=policy, start=None, on_update=None
        )
    finally:
        distributed.shutdown()
