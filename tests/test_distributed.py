"""DD-PPO on torch.distributed: 2 real gloo ranks on this machine, launched by torch's own launcher."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from registries import rank_pid
from typer.testing import CliRunner

from cli import app
from transfer.config import load_config
from transfer.learn.policy import build_policy
from transfer.learn.ppo.cue_env import make_cue_env
from transfer.learn.ppo.loss import LossCoefs, normalize_advantages, ppo_loss
from transfer.learn.ppo.rollout import Rollout
from transfer.learn.ppo.sampler import Sampler
from transfer.learn.ppo.trainer import Trainer
from transfer.runs.store import RunStore

HERE = Path(__file__).resolve().parent
EQUIV = ["ppo.workers=0", "ppo.num_envs=4", "ppo.minibatches=1", "model.bottleneck=none", "ppo.epochs=2"]
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
runner = CliRunner()


def fixed_rollout(cfg, trainer: Trainer, steps: int = 12) -> Rollout:
    """Random observations and rewards, with actions and log-probabilities the policy itself gives."""
    g = torch.Generator().manual_seed(1)
    n, ro = cfg.ppo.num_envs, trainer.collect(steps)  # shapes and dtypes of a real rollout
    ro.obs.copy_(torch.randn(ro.obs.shape, generator=g).abs())
    ro.rewards.copy_(torch.randn(steps, n, generator=g))
    ro.dones.copy_((torch.rand(steps, n, generator=g) < 0.2).float())
    ro.masks[1:] = 1.0 - ro.dones[:-1]
    ro.values.copy_(torch.randn(steps + 1, n, generator=g))
    with torch.no_grad():
        out = trainer.policy(ro.obs, ro.goal, ro.prev_action, ro.hidden0, ro.masks)
        logp = torch.log_softmax(out.logits, -1)
        ro.actions.copy_(
            torch.multinomial(logp.exp().reshape(-1, logp.shape[-1]), 1, generator=g).reshape(steps, n)
        )
        ro.logp.copy_(
            logp.gather(-1, ro.actions[..., None]).squeeze(-1) + 0.05 * torch.randn(steps, n, generator=g)
        )
    return ro


@pytest.fixture(scope="module")
def ranks(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One 2-rank torchrun job (tests/ddppo_rank.py), and the 1-process update it is compared with."""
    out = tmp_path_factory.mktemp("ranks")
    cfg = load_config("smoke", overrides=EQUIV)
    trainer = Trainer(cfg, build_policy(cfg), Sampler(make_cue_env, 4, 0, cfg.run.seed))
    ro = fixed_rollout(cfg, trainer)
    # not collected, imitation
    fields = {
        f.name: getattr(ro, f.name)
        for f in dataclasses.fields(ro)
        if isinstance(getattr(ro, f.name), torch.Tensor)
    }
    torch.save({"overrides": EQUIV, "rollout": fields}, out / "equiv.pt")
    single = Trainer(cfg, build_policy(cfg), Sampler(make_cue_env, 4, 0, cfg.run.seed))
    single.update(ro)
    torch.save(single.policy.state_dict(), out / "equiv-single.pt")
    proc = subprocess.run(
        [*TORCHRUN, str(HERE / "ddppo_rank.py"), str(out)], capture_output=True, text=True, timeout=180
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_two_rank_update_matches_one_process_on_the_combined_batch(ranks: Path) -> None:
    single = torch.load(ranks / "equiv-single.pt")
    r0, r1 = torch.load(ranks / "equiv-rank0.pt"), torch.load(ranks / "equiv-rank1.pt")
    start = build_policy(load_config("smoke", overrides=EQUIV)).state_dict()
    moved = 0
    for name, want in single.items():
        assert torch.equal(r0[name], r1[name]), name  # the ranks agree bit for bit
        torch.testing.assert_close(r0[name], want, rtol=1e-5, atol=1e-6, msg=name)
        moved += not torch.equal(want, start[name])
    assert moved > 10  # the update really changed the trained tensors


def test_parameters_stay_identical_on_both_ranks_after_every_update(ranks: Path) -> None:
    r0, r1 = (json.loads((ranks / f"sync-rank{r}.json").read_text()) for r in (0, 1))
    assert len(r0) == len(r1) == 4
    assert [u["params"] for u in r0] == [u["params"] for u in r1]
    assert len({u["params"] for u in r0}) == 4  # each update moved them
    assert [u["data"] for u in r0] != [u["data"] for u in r1]  # from different episodes and action samples
    # env steps of both ranks
    assert [u["step"] for u in r0] == [u["step"] for u in r1] == [64, 128, 192, 256]


def test_straggler_rule_cuts_the_slow_rank_and_keeps_parameters_identical(ranks: Path) -> None:
    r0, r1 = (json.loads((ranks / f"preempt-rank{r}.json").read_text()) for r in (0, 1))
    assert [u["params"] for u in r0] == [u["params"] for u in r1]
    assert all(u["collected"] == 16 for u in r0)
    assert all(4 <= u["collected"] < 16 for u in r1)  # never below a quarter of the rollout
    total = 0
    for fast, slow in zip(r0, r1):
        total += 2 * (fast["collected"] + slow["collected"])
        assert fast["step"] == slow["step"] == total


def test_padding_rows_weigh_nothing_in_normalisation_and_loss() -> None:
    """A rollout the straggler rule cut short: its padding rows change neither advantages nor loss."""
    adv = torch.randn(8, 6)
    whole = normalize_advantages(adv)
    padded = torch.cat([adv, torch.full((4, 6), 7.0)])
    weights = torch.cat([torch.ones(8, 6), torch.zeros(4, 6)])
    torch.testing.assert_close(normalize_advantages(padded, weights)[:8], whole)
    # the sums path, one "rank"
    torch.testing.assert_close(normalize_advantages(adv, None, lambda x: x), whole)
    new, old, values = torch.randn(12, 6) * 0.1 - 1.5, torch.randn(12, 6) * 0.1 - 1.5, torch.randn(12, 6)
    ret, ent = torch.randn(12, 6), torch.rand(12, 6)
    before = values + torch.randn(12, 6) * 0.2  # the rollout's values, for the clipped value loss
    for clipped in (False, True):
        coefs = LossCoefs(0.1, 0.5, 0.01, value_clip=clipped)
        cut = ppo_loss(
            new, old, normalize_advantages(padded, weights), values, ret, ent, coefs, weights, before
        )
        short = ppo_loss(new[:8], old[:8], whole, values[:8], ret[:8], ent[:8], coefs, old_values=before[:8])
        for a, b in zip(dataclasses.astuple(cut), dataclasses.astuple(short)):
            torch.testing.assert_close(a, b)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cli", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


def test_torchrun_pretrain_writes_one_run_from_rank_zero(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    cmd = [
        *TORCHRUN,
        "-m",
        "cli",
        "pretrain",
        "--preset",
        "smoke",
        "--db",
        str(db),
        "--set",
        "ppo.workers=0",
        "--set",
        "run.eval_episodes=1",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("finished: 256 steps") == 1  # rank 0 alone prints
    store = RunStore.open(db)
    runs = store.list_runs("pretrain")
    assert len(runs) == 1 and runs[0]["status"] == "finished" and runs[0]["summary"]["steps"] == 256
    assert len(store.list_runs("eval")) == 1
    rows = store.metrics(runs[0]["id"])
    keys = [(r["step"], r["name"]) for r in rows]
    assert len(keys) == len(set(keys))
    # 4 envs over 2 ranks, 16 steps: 64 env steps an update
    assert sorted({r["step"] for r in rows}) == [
        64,
        128,
        192,
        256,
    ]
    assert [c["step"] for c in store.checkpoints(runs[0]["id"])] == [128, 256]


def test_world_size_that_does_not_divide_the_envs_is_one_line_and_no_run(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    result = runner.invoke(app, ["pretrain", "--preset", "smoke", "--db", str(db), "--nproc", "3"])
    assert result.exit_code == 2 and result.stderr.count("\n") == 1, result.output
    assert (
        "ppo.num_envs (4) is not divisible by the world size (3)" in result.stderr
        and "allowed world sizes: 1, 2, 4" in result.stderr
    )
    assert not db.exists() or RunStore.open(db).list_runs() == []


def test_killed_rank_crashes_the_run_and_resume_on_two_ranks_completes_it(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    args = ["--db", str(db)]
    sets = [
        "--set",
        "ppo.total_steps=1024",
        "--set",
        "run.checkpoint_every=64",
        "--set",
        "run.eval_episodes=0",
        "--set",
        "ppo.workers=0",
    ]
    proc = subprocess.Popen(
        _cli("pretrain", "--preset", "smoke", "--nproc", "2", *args, *sets),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    deadline, victim = time.time() + 120, None
    while time.time() < deadline and victim is None:
        if db.exists():
            runs = RunStore.open(db).list_runs()
            if runs and len(RunStore.open(db).checkpoints(runs[0]["id"])) >= 2:
                victim = rank_pid(proc.pid, 1)
        time.sleep(0.2)
    assert victim is not None, "rank 1 never reached two checkpoints"
    os.kill(victim, signal.SIGKILL)  # a worker rank dies mid-run
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stderr
    assert "rank 1" in stderr and "SIGKILL" in stderr and "transfer resume" in stderr
    store = RunStore.open(db)
    run = store.list_runs()[0]
    assert run["status"] in ("crashed", "failed")
    killed_at = store.checkpoints(run["id"])[-1]["step"]
    assert killed_at < 1024
    resumed = subprocess.run(
        _cli("resume", run["id"], "--nproc", "2", *args),
        capture_output=True,
        text=True,
        timeout=180,
        env=_env(),
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    store = RunStore.open(db)
    assert len(store.list_runs()) == 1  # one registry row for the run, before and after the resume
    done = store.get(run["id"])
    assert done["status"] == "finished" and done["summary"]["steps"] == 1024
    rows = store.metrics(run["id"])
    keys = [(r["step"], r["name"]) for r in rows]
    assert len(keys) == len(set(keys))
    steps = sorted({r["step"] for r in rows if r["name"] == "train/fps"})
    assert steps[-1] == 1024 and steps[0] == 64
