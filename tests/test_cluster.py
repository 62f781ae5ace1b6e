"""Past one machine, on a real local cluster: a sweep on a two-node Ray cluster with a worker killed
mid-trial, and DD-PPO across two torchrun "nodes" on loopback.

Both bind to 127.0.0.1 only. Ray replaces a loopback node address with the machine's own unless it
runs in its single-host mode (`RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`, ray/_private/ray_constants.py
and services.resolve_ip_for_localhost); its `ray.cluster_utils.Cluster` helper (what Ray's own tests
use) then starts several raylets, each a node with its own CPUs, all on loopback. `ray start
--address` refuses a second node in that mode, so the helper stands in for it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from registries import SMOKE_TRIALS, copy_registry, rank_pid, smoke_source
from typer.testing import CliRunner

from cli import app
from transfer.errors import UserError
from transfer.runs.store import RunStore

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
LOOPBACK_ONLY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
ENV = {**os.environ, **LOOPBACK_ONLY, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
TASK = "ray::remote_trial"  # the process title of a Ray worker running a trial
SMALL = [*SMOKE_TRIALS, "--lrs", "1e-4,3e-4"]


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """One finished smoke pretrain: (db, run id). Tests copy the db."""
    return smoke_source(tmp_path_factory.mktemp("source"))


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[str]:
    """A head with no CPUs (it only schedules) and two worker nodes of one CPU each: the head's address."""
    saved = {k: os.environ.get(k) for k in LOOPBACK_ONLY}
    # before Ray's first import: it reads the switch once (ray_constants), and a driver in this
    # process that missed it would look for the cluster at the machine's address and wait forever
    os.environ.update(LOOPBACK_ONLY)
    from ray._private import ray_constants
    from ray.cluster_utils import Cluster

    assert not ray_constants.ENABLE_RAY_CLUSTER, (
        "ray was imported in this process before the fixture set its mode"
    )
    memory = 100 * 1024 * 1024  # object store per node: a trial's pack is a few MB
    loop = {"node_ip_address": "127.0.0.1", "object_store_memory": memory}
    cluster = Cluster(
        initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False, **loop}
    )
    try:
        for _ in range(2):
            cluster.add_node(num_cpus=1, **loop)
        cluster.wait_for_nodes()
        yield cluster.address
    finally:
        cluster.shutdown()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_copy = copy_registry


def _sweep(db: Path, src: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "cli", "sweep", "--from", src, *SMALL, *extra, "--db", str(db)]


def _trial_pids() -> list[int]:
    """Ray worker processes running a trial now (Ray titles a busy worker `ray::<task name>`)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if (entry / "cmdline").read_bytes().startswith(TASK.encode()):
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def _listening_ports() -> dict[str, set[str]]:
    """Listening TCP sockets by local address (/proc/net/tcp*), to check nothing binds past loopback."""
    out: dict[str, set[str]] = {}
    for name in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{name}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A":  # LISTEN
                host, port = fields[1].split(":")
                out.setdefault(host, set()).add(str(int(port, 16)))
    return out


def _export(db: Path, sweep: str) -> str:
    result = runner.invoke(app, ["export", "--sweep", sweep, "--format", "csv", "--db", str(db)])
    assert result.exit_code == 0, result.output
    return result.stdout


def test_a_ray_sweep_survives_a_killed_worker_and_matches_the_local_table(
    source: tuple[Path, str], ray_cluster: str, tmp_path: Path
) -> None:
    src_db, src = source
    loopback = {"0100007F", "0000000000000000FFFF00000100007F"}  # 127.0.0.1, as IPv4 and as mapped IPv6
    before = _listening_ports()
    db = _copy(src_db, tmp_path / "ray")
    proc = subprocess.Popen(
        _sweep(db, src, "--backend", "ray", "--address", ray_cluster),
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    victim = None
    try:
        deadline = time.time() + 120
        while victim is None and time.time() < deadline and proc.poll() is None:
            busy = _trial_pids()
            if busy:
                time.sleep(3.0)  # into the trial: its scratch registry made, its scenes loading
                if busy[0] in _trial_pids():
                    victim = busy[0]
                    os.kill(victim, signal.SIGKILL)
            time.sleep(0.1)
        opened = _listening_ports()
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert victim is not None, f"no trial was seen running (rc {proc.returncode}): {stderr[-3000:]}"
    assert proc.returncode == 0, stderr[-3000:]
    sweep = re.search(r"^sweep (s-[0-9a-f]{8}): 2 trials$", stdout, re.M).group(1)  # type: ignore[union-attr]
    # every socket Ray opened listens on loopback only
    new = {host for host, ports in opened.items() if ports - before.get(host, set())}
    assert new and new <= loopback, new

    with sqlite3.connect(db) as con:
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        trials = con.execute("SELECT lr, seed, status, run, attempts FROM trials ORDER BY lr").fetchall()
        adapts = con.execute("SELECT id, parent, status FROM runs WHERE kind = 'adapt'").fetchall()
        status = con.execute("SELECT status FROM sweeps WHERE id = ?", [sweep]).fetchone()[0]
    assert status == "finished"
    assert [(lr, seed, st) for lr, seed, st, _, _ in trials] == [(1e-4, 0, "finished"), (3e-4, 0, "finished")]
    # exactly one run a trial, though one trial ran twice (its first attempt's worker killed)
    assert sorted(r for *_, r, _ in trials) == sorted(a[0] for a in adapts) and len(adapts) == 2
    assert all(p == src and st == "finished" for _, p, st in adapts)
    store = RunStore.open(db)
    for _, _, _, run, _ in trials:
        assert store.checkpoints(run), run  # the trial's checkpoint came back with it
        assert (db.parent / "checkpoints" / run).is_dir()

    # The same spec and seed on the local backend, one thread a trial as on the Ray workers.
    local = _copy(src_db, tmp_path / "local")
    done = subprocess.run(
        _sweep(local, src, "--jobs", "2"), cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=240
    )
    assert done.returncode == 0, done.stderr[-3000:]
    table = _export(db, sweep)
    assert len(table.splitlines()) >= 3, table  # a header and the adapted and zero-shot rows
    assert table == _export(local, sweep)


def test_bad_backend_input_is_one_line_and_writes_nothing(source: tuple[Path, str], tmp_path: Path) -> None:
    src_db, src = source
    db = _copy(src_db, tmp_path / "bad")
    with socketserver_port() as closed:
        cases = {
            "unknown backend": (
                _sweep(db, src, "--backend", "slurm"),
                "--backend 'slurm': unknown; allowed: local, ray",
            ),
            "unreachable head": (
                _sweep(db, src, "--backend", "ray", "--address", f"127.0.0.1:{closed}"),
                f"--address 127.0.0.1:{closed}: no Ray head answers there",
            ),
            "not an address": (_sweep(db, src, "--backend", "ray", "--address", "head"), "not HOST:PORT"),
            "jobs with ray": (
                _sweep(db, src, "--backend", "ray", "--jobs", "2"),
                "--jobs 2: the local backend's",
            ),
            "address without ray": (
                _sweep(db, src, "--address", "127.0.0.1:1"),
                "allowed: with --backend ray",
            ),
            "cpus without ray": (
                _sweep(db, src, "--cpus-per-trial", "2"),
                "--cpus-per-trial 2: a Ray task's",
            ),
        }
        for what, (cmd, message) in cases.items():
            done = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
            assert done.returncode == 2 and message in done.stderr, (what, done.stderr)
            assert done.stderr.strip().count("\n") == 0, (what, done.stderr)
    # Ray missing: its import made to fail, as on a machine without the extra
    no_ray = "import sys; sys.modules['ray'] = None; from cli import main; main()"
    done = subprocess.run(
        [sys.executable, "-c", no_ray, *_sweep(db, src, "--backend", "ray")[3:]],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "pip install 'transfer[ray]'" in done.stderr, done.stderr
    assert done.stderr.strip().count("\n") == 0, done.stderr
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT COUNT(*) FROM sweeps").fetchone() == (0,)


class socketserver_port:
    """A loopback port nothing listens on (bound, then closed), for the duration of a block."""

    def __enter__(self) -> int:
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return int(s.getsockname()[1])

    def __exit__(self, *exc: object) -> None:
        return None


def _node(
    rank: int,
    port: int,
    db: Path,
    extra: list[str],
    command: list[str] | None = None,
) -> subprocess.Popen:
    """One torchrun "node" of a two-node job: its own launcher, rendezvous at node 0's 127.0.0.1:port
    (static: `--node-rank` is the node's rank; c10d's rendezvous ranks nodes by host and pid instead,
    torch/distributed/elastic/rendezvous/dynamic_rendezvous.py, so rank 0 could land on either)."""
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes",
        "2",
        "--nproc-per-node",
        "1",
        "--node-rank",
        str(rank),
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(port),
        "--local-addr",
        "127.0.0.1",
        "-m",
        "cli",
        *(command or ["pretrain"]),
        *extra,
        "--db",
        str(db),
    ]
    return subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_ddppo_across_two_nodes_equals_two_ranks_on_one(tmp_path: Path) -> None:
    import socket

    from transfer.runs.checkpoints import load_checkpoint

    extra = ["--preset", "smoke", "--set", "ppo.workers=0", "--set", "run.eval_episodes=1"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    head_db = tmp_path / "head" / "runs.db"
    other_db = tmp_path / "nowhere" / "runs.db"  # node 1 is given a path, and must not need it
    nodes = [_node(0, port, head_db, extra), _node(1, port, other_db, extra)]
    outs = [p.communicate(timeout=170) for p in nodes]
    for p, (_, err) in zip(nodes, outs):
        assert p.returncode == 0, err[-3000:]
    assert outs[0][0].count("finished: 256 steps") == 1 and "finished" not in outs[1][0]
    assert not other_db.parent.exists()  # the other node wrote nothing: no registry, no checkpoint

    one = tmp_path / "one" / "runs.db"
    done = subprocess.run(
        [sys.executable, "-m", "cli", "pretrain", *extra, "--nproc", "2", "--db", str(one)],
        cwd=ROOT,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=170,
    )
    assert done.returncode == 0, done.stderr[-3000:]

    def result(db: Path) -> tuple[list[tuple[int, str, float]], dict[str, torch.Tensor], int]:
        store = RunStore.open(db)
        (run,) = store.list_runs("pretrain")
        metrics = [
            (m["step"], m["name"], m["value"]) for m in store.metrics(run["id"]) if m["name"] != "train/fps"
        ]
        last = store.checkpoints(run["id"])[-1]
        state = load_checkpoint(Path(last["path"]))
        return metrics, state.model_state, last["step"]

    (m2, w2, s2), (m1, w1, s1) = result(head_db), result(one)
    assert s2 == s1 == 256
    timing = re.compile(r"time|fps|_s$|seconds")
    assert [m for m in m2 if not timing.search(m[1])] == [m for m in m1 if not timing.search(m[1])]
    assert w2.keys() == w1.keys() and all(torch.equal(w2[k], w1[k]) for k in w1)
    json.dumps(m2)  # plain numbers, as the registry holds them


def test_a_node_lost_mid_run_is_resumed_on_two_nodes_from_its_last_checkpoint(tmp_path: Path) -> None:
    import socket

    sets = ["--set", "ppo.workers=0", "--set", "run.eval_episodes=0", "--set", "run.checkpoint_every=64"]
    extra = ["--preset", "smoke", "--set", "ppo.total_steps=4096", *sets]
    head_db, other_db = tmp_path / "head" / "runs.db", tmp_path / "nowhere" / "runs.db"

    def port() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return int(s.getsockname()[1])

    first = port()
    head = _node(0, first, head_db, extra)
    other = _node(1, first, other_db, extra)
    deadline, store, run = time.time() + 120, None, None
    while time.time() < deadline and run is None:
        if head_db.exists():
            store = RunStore.open(head_db)
            runs = store.list_runs("pretrain")
            if runs and len(store.checkpoints(runs[0]["id"])) >= 2:
                run = runs[0]["id"]
        time.sleep(0.2)
    assert run is not None and store is not None, "the run never reached two checkpoints"
    # Node 1 is lost: its launcher and its rank at once (torch's elastic agent starts each rank in a
    # session of its own, so the launcher's process group alone would leave the rank running).
    rank = rank_pid(other.pid, 1)
    assert rank is not None, "node 1's rank process was not found"
    for pid in (other.pid, rank):
        os.kill(pid, signal.SIGKILL)
    other.communicate(timeout=30)
    _, err = head.communicate(timeout=150)
    assert head.returncode != 0, err[-2000:]
    row = RunStore.open(head_db).get(run)
    assert row["status"] in ("crashed", "failed"), row["status"]
    lost_at = RunStore.open(head_db).checkpoints(run)[-1]["step"]
    assert lost_at < 4096

    second = port()
    nodes = [
        _node(0, second, head_db, [], command=["resume", run]),
        _node(1, second, other_db, [], command=["resume", run]),
    ]
    outs = [p.communicate(timeout=170) for p in nodes]
    for p, (_, e) in zip(nodes, outs):
        assert p.returncode == 0, e[-3000:]
    assert not other_db.parent.exists()  # node 1 read no registry and no checkpoint of its own
    store = RunStore.open(head_db)
    done = store.get(run)
    assert done["status"] == "finished" and done["summary"]["steps"] == 4096
    steps = sorted({m["step"] for m in store.metrics(run) if m["name"] == "train/fps"})
    assert steps[0] == 64 and steps[-1] == 4096 and len(steps) == len(set(steps))
    assert any(s > lost_at for s in steps)


def test_a_trial_that_fails_on_its_worker_is_crashed_with_its_own_error(
    source: tuple[Path, str], ray_cluster: str, tmp_path: Path
) -> None:
    from transfer.jobs import cluster
    from transfer.jobs.sweep import SweepSpec, open_sweep
    from transfer.requests import Backend
    from transfer.runs.sweeps import trials

    src_db, src = source
    store = RunStore.open(_copy(src_db, tmp_path / "fails"))
    # A key the config does not have: `transfer sweep` refuses it on the head before any task; given
    # straight to the backend, it fails inside the worker's plan, the way a trial's own bug would.
    spec = SweepSpec(
        src,
        "sapien-scenes",
        "policy,codebook",
        (1e-4,),
        (0,),
        preset="smoke",
        overrides=("ppo.no_such_key=1",),
    )
    sweep = open_sweep(store, spec)
    backend = Backend("ray", ray_cluster)
    with cluster.session(backend) as ray:
        # more CPUs than any node has: refused, where Ray would hold the task forever
        with pytest.raises(UserError, match=r"--cpus-per-trial 2: no node .* allowed: 1 to 1$"):
            cluster.run_trials(ray, store, spec, sweep, Backend("ray", ray_cluster, cpus_per_trial=2))
        assert [r["status"] for r in trials(store, sweep)] == ["pending"]
        cluster.run_trials(ray, store, spec, sweep, backend)
    (t,) = trials(store, sweep)
    assert t["status"] == "crashed" and t["run"] is None and store.list_runs("adapt") == []
    assert t["error"].startswith("UserError: ") and "no_such_key" in t["error"] and "\n" not in t["error"]
    open_sweep(store, spec)  # the same command again: the crashed trial is pending, to run once more
    assert [r["status"] for r in trials(store, sweep)] == ["pending"]
