"""DD-PPO's side of torch.distributed: process group, collectives, and the straggler counter.

Every rank runs the same program (torchrun's contract: RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR,
MASTER_PORT in the environment). `setup` joins the group; without WORLD_SIZE > 1 nothing is
initialised and every helper is the identity, so the single-process trainer pays nothing.

Two groups: the default one (gloo, for small Python objects: the run id, a checkpoint path,
metrics) and the training group for tensors (gloo on CPU, NCCL on CUDA) with the collective
timeout of `run.dist_timeout_s`, so a rank whose peer died raises instead of waiting forever.
The rendezvous store (a TCPStore, hosted by torchrun's agent or by rank 0) also carries the
straggler rule's counters: one key per rollout that each rank increments when it has finished.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from transfer.errors import UserError

DEFAULT_TIMEOUT_S = 120.0  # RunConfig.dist_timeout_s's default; also the handshake's timeout
SUMMED_METRICS = frozenset({"train/episodes"})  # counts add up across ranks; every other metric is averaged


class DistributedError(RuntimeError):
    """Ranks disagree (parameters diverged) or a peer could not be reached."""


@dataclass
class _Group:
    tensors: Any = None  # the training group (None: the default group)
    store: Any = None  # the rendezvous TCPStore, under a prefix of ours
    timeout_s: float = DEFAULT_TIMEOUT_S
    device: torch.device = torch.device("cpu")


_group = _Group()


# -- joining and leaving -------------------------------------------------------------------


def launched_world_size() -> int:
    """WORLD_SIZE as torchrun (or `--nproc`) set it; 1 outside a launcher."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def is_main() -> bool:
    return rank() == 0


def resolve_device(name: str) -> torch.device:
    """`auto`: CUDA when there is one, else CPU; with several local ranks each takes GPU LOCAL_RANK."""
    if name not in ("auto", "cpu", "cuda"):
        raise UserError(f"unknown device {name!r}; allowed: auto, cpu, cuda")
    cuda = torch.cuda.is_available()
    if name == "cuda" and not cuda:
        raise UserError(
            f"--device cuda: no CUDA device visible (torch {torch.__version__}); allowed here: auto, cpu"
        )
    if name == "cpu" or not cuda:
        return torch.device("cpu")
    return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")) % torch.cuda.device_count())


def setup(timeout_s: float | None = None, device: str = "cpu") -> None:
    """Join the process group from torchrun's variables (no-op when WORLD_SIZE <= 1); idempotent.

    Called with no settings (a handshake on gloo with the default timeout, enough to broadcast a
    run's config) or with the run's timeout and device: these build the training group (NCCL
    for CUDA) when they differ from the default group's. Every rank must call it alike.
    """
    if launched_world_size() <= 1:
        return
    if not is_distributed():
        addr, port = os.environ.get("MASTER_ADDR", "?"), os.environ.get("MASTER_PORT", "?")
        seconds = timeout_s or DEFAULT_TIMEOUT_S
        timeout = timedelta(seconds=seconds)
        try:
            store, r, w = next(dist.rendezvous("env://", timeout=timeout))
            dist.init_process_group(
                "gloo", store=dist.PrefixStore("pg", store), rank=r, world_size=w, timeout=timeout
            )
        except (RuntimeError, ValueError) as e:  # DistStoreError and friends are RuntimeErrors
            raise UserError(
                f"cannot join the rendezvous at {addr}:{port} within {seconds:g} s "
                f"(RANK {os.environ.get('RANK')}, WORLD_SIZE {os.environ.get('WORLD_SIZE')}): {str(e).splitlines()[0]}"
            ) from None
        _group.store, _group.timeout_s = dist.PrefixStore("ddppo", store), seconds
    if timeout_s is None:
        return
    dev = resolve_device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if dev != _group.device or timeout_s != _group.timeout_s:
        backend = "nccl" if dev.type == "cuda" else "gloo"
        _group.tensors = dist.new_group(
            list(range(world_size())), timeout=timedelta(seconds=timeout_s), backend=backend
        )
        _group.timeout_s, _group.device = timeout_s, dev


def shutdown() -> None:
    if is_distributed():
        dist.destroy_process_group()
    _group.tensors, _group.store, _group.timeout_s, _group.device = (
        None,
        None,
        DEFAULT_TIMEOUT_S,
        torch.device("cpu"),
    )


def shard(num_envs: int, workers: int, world: int | None = None) -> tuple[int, int, int]:
    """This rank's (envs, index of its first env, sampler processes): num_envs and workers are job-wide.

    `world` checks a world size before the ranks exist (the launcher does); default this job's.
    """
    w = world_size() if world is None else world
    if num_envs % w:
        divisors = ", ".join(str(d) for d in range(1, num_envs + 1) if num_envs % d == 0)
        raise UserError(
            f"ppo.num_envs ({num_envs}) is not divisible by the world size ({w}); each rank steps num_envs / world size envs; allowed world sizes: {divisors}"
        )
    n = num_envs // w
    return n, rank() * n, 0 if workers == 0 else min(n, max(1, workers // w))


# -- collectives ------------------------------------------------------------------------------


def allreduce_sum(x: torch.Tensor) -> torch.Tensor:
    """The sum over ranks of a tensor (a new one; the tensor itself outside a distributed run)."""
    if not is_distributed():
        return x
    out = x.detach().clone()
    dist.all_reduce(out, group=_group.tensors)
    return out


def allreduce_gradients(params: list[nn.Parameter]) -> None:
    """Average gradients over ranks in one flat buffer (one collective per minibatch).

    Every rank then holds the same bits, so clipping and Adam keep parameters bit-identical.
    A parameter without a gradient (unused in this forward) is left alone on every rank alike.
    """
    if not is_distributed():
        return
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, group=_group.tensors)
    flat /= world_size()
    offset = 0
    for g in grads:
        g.copy_(flat[offset : offset + g.numel()].view_as(g))
        offset += g.numel()


def broadcast_parameters(module: nn.Module) -> None:
    """Rank 0's parameters and buffers on every rank, then a checksum check that they agree."""
    if not is_distributed():
        return
    tensors = list(module.state_dict().values())
    flat = torch.cat(
        [t.detach().reshape(-1).to(torch.float64 if t.is_floating_point() else torch.int64) for t in tensors]
    )
    dist.broadcast(flat, src=0, group=_group.tensors)
    offset = 0
    with torch.no_grad():
        for t in tensors:
            t.copy_(flat[offset : offset + t.numel()].view_as(t).to(t.dtype))
            offset += t.numel()
    verify_identical(module)


def parameter_digest(module: nn.Module) -> str:
    """sha256 of every parameter and buffer's bytes, in state_dict order."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def verify_identical(module: nn.Module) -> None:
    """Raise unless every rank holds bit-identical parameters (one all-gather of a 64-bit checksum)."""
    if not is_distributed():
        return
    mine = parameter_digest(module)
    digests = gather_objects(mine[:16])
    if len(set(digests)) > 1:
        raise DistributedError(
            f"parameters differ across ranks (checksums {', '.join(digests)}); a rank diverged"
        )


def broadcast_object(obj: Any) -> Any:
    """Rank 0's object on every rank (pickled; small things: a run id, a config, a plan)."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_objects(obj: Any) -> list[Any]:
    """Every rank's object, in rank order, on every rank."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def allreduce_metrics(metrics: dict[str, float]) -> dict[str, float]:
    """One dict for the whole job: the mean over the ranks that report a key (counts are summed)."""
    if not is_distributed():
        return metrics
    merged: dict[str, list[float]] = {}
    for part in gather_objects(metrics):
        for k, v in part.items():
            merged.setdefault(k, []).append(float(v))
    return {k: float(sum(v)) if k in SUMMED_METRICS else float(sum(v) / len(v)) for k, v in merged.items()}


# -- the straggler rule (DD-PPO's preemption) ------------------------------------------------


def ranks_needed(sync_fraction: float) -> int | None:
    """How many finished ranks end everyone's rollout; None when the rule is off (1.0, or one rank)."""
    w = world_size()
    if w == 1 or sync_fraction >= 1.0:
        return None
    return max(1, math.ceil(sync_fraction * w))


def rollouts_finished(key: str) -> int:
    """Ranks that have finished the rollout `key` (a store round trip)."""
    return int(_group.store.add(key, 0))


def finish_rollout(key: str) -> None:
    _group.store.add(key, 1)


def forget_rollout(key: str) -> None:
    """Drop a rollout's counter once every rank is past it (rank 0 only)."""
    if is_main():
        _group.store.delete_key(key)
