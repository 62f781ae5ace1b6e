"""Pretraining end to end: real PPO in the real houses, runs and checkpoints in a real SQLite file."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from test_events import assert_scalars_are_the_registrys, read_events
from typer.testing import CliRunner

from cli import app
from transfer.config import load_config
from transfer.errors import UserError
from transfer.jobs.training import pretrain, resolve_config
from transfer.learn.policy import build_policy
from transfer.runs.store import RunStore

runner = CliRunner()


@pytest.mark.parametrize("model", ["codebook", "baseline"])
def test_smoke_pretrain_finishes_with_metrics_and_a_checkpoint(tmp_path: Path, model: str) -> None:
    db = tmp_path / "runs.db"
    t0 = time.perf_counter()
    result = runner.invoke(app, ["pretrain", "--model", model, "--preset", "smoke", "--db", str(db)])
    assert result.exit_code == 0, result.output
    assert time.perf_counter() - t0 < 60
    listed = json.loads(runner.invoke(app, ["runs", "--json", "--db", str(db)]).stdout)
    assert [r["kind"] for r in listed] == ["pretrain", "eval"]  # the end-of-training val score is an eval run
    run = listed[0]
    assert listed[1]["parent"] == run["id"] and run["summary"]["val_eval"] == listed[1]["id"]
    assert run["status"] == "finished" and run["kind"] == "pretrain"
    assert run["config"]["model"]["bottleneck"] == ("none" if model == "baseline" else "codebook")
    assert run["summary"]["steps"] == 256 and "val/success_rate" in run["summary"]
    assert run["checkpoints"] and Path(run["checkpoints"][-1]["path"], "model.safetensors").exists()
    names = {m["name"] for m in RunStore.open(db).metrics(run["id"])}
    assert {"losses/policy", "losses/value", "train/fps"} <= names
    assert ("codebook/perplexity" in names) == (model == "codebook")


def test_bad_config_leaves_no_run_behind(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    for args, fragment in (
        (["--set", "ppo.clipp=0.2"], "unknown config key 'ppo.clipp'; allowed in ppo:"),
        (["--set", "ppo.lr=-1"], "config ppo.lr: Input should be greater than 0"),
        (["--model", "transformer"], "unknown model 'transformer'; allowed: baseline, codebook"),
        (["--preset", "huge"], "unknown preset 'huge'; allowed: smoke, demo, bench, paper"),
        (
            ["--set", "domain.reward.shaping=closest"],
            "config domain.reward.shaping: Input should be 'l2_positive_only', 'delta' or 'positive_only'",
        ),
        (
            ["--set", "domain.reward.failed_stop=1"],
            "config domain.reward.failed_stop: Input should be less than or equal to 0",
        ),
        (
            ["--set", "domain.failed_done_ends=maybe"],
            "config domain.failed_done_ends: Input should be a valid boolean",
        ),
        (
            ["--set", "domain.reward.coverage=-1"],
            "config domain.reward.coverage: Input should be greater than or equal to 0",
        ),
    ):
        result = runner.invoke(app, ["pretrain", "--preset", "smoke", "--db", str(db), *args])
        assert result.exit_code == 2 and fragment in result.stderr and result.stderr.count("\n") == 1, (
            result.output
        )
    assert RunStore.open(db).list_runs() == [] if db.exists() else True


def test_the_configured_reward_reaches_the_training_envs() -> None:
    from transfer.jobs.training import env_factory

    cfg = load_config(
        "smoke",
        overrides=[
            "domain.reward.shaping=positive_only",
            "domain.reward.failed_stop=-0.2",
            "domain.reward.success=5",
        ],
    )
    env = env_factory(cfg)()
    r = env.domain.reward
    assert (r.shaping, r.failed_stop, r.success, r.step_penalty, r.shaping_weight) == (
        "positive_only",
        -0.2,
        5.0,
        -0.01,
        1.0,
    )
    env.close()
    default = env_factory(load_config("smoke"))()
    assert default.domain.reward == type(r)()  # the paper's reward unless configured
    default.close()


def test_seeded_runs_reproduce_the_same_first_update() -> None:
    from transfer.learn.ppo.cue_env import make_cue_env
    from transfer.learn.ppo.sampler import Sampler
    from transfer.learn.ppo.trainer import Trainer

    cfg = load_config("smoke", overrides=["ppo.workers=0"])
    params = []
    for _ in range(2):
        trainer = Trainer(cfg, build_policy(cfg), Sampler(make_cue_env, cfg.ppo.num_envs, 0, cfg.run.seed))
        trainer.update(trainer.collect(16))
        params.append(torch.cat([p.detach().flatten() for p in trainer.policy.parameters()]))
    assert torch.equal(params[0], params[1])
    other = load_config("smoke", overrides=["ppo.workers=0", "run.seed=1"])
    assert not torch.equal(
        torch.cat([p.detach().flatten() for p in build_policy(other).parameters()]), params[0]
    )


def test_killed_run_is_crashed_and_resume_completes_it(tmp_path: Path) -> None:
    db = tmp_path / "runs.db"
    args = [
        "pretrain",
        "--preset",
        "smoke",
        "--db",
        str(db),
        "--set",
        "ppo.total_steps=1024",
        "--set",
        "run.checkpoint_every=64",
        "--set",
        "run.eval_episodes=0",
    ]
    proc = subprocess.Popen(
        [sys.executable, "-c", "from cli import main; main()", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    deadline = time.time() + 90
    store = None
    while time.time() < deadline:
        if db.exists():
            store = RunStore.open(db)
            runs = store.list_runs()
            if runs and len(store.checkpoints(runs[0]["id"])) >= 2:
                break
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the trainer and its sampler workers, mid-run
    proc.wait()
    assert store is not None
    run = store.list_runs()[0]
    assert run["status"] == "crashed"
    killed_at = store.checkpoints(run["id"])[-1]["step"]
    assert killed_at < 1024
    # the killed process's view holds its steps up to a checkpoint at least (flushed at each)
    before = read_events(db, run["id"])["scalars"]["train/fps"]
    assert before and max(s for s, _ in before) >= store.checkpoints(run["id"])[-2]["step"]
    result = runner.invoke(app, ["resume", run["id"], "--db", str(db)])
    assert result.exit_code == 0, result.output
    done = RunStore.open(db).get(run["id"])
    assert done["status"] == "finished" and done["summary"]["steps"] == 1024
    rows = RunStore.open(db).metrics(run["id"])
    keys = [(r["step"], r["name"]) for r in rows]
    assert len(keys) == len(set(keys))  # no duplicated metric rows
    steps = sorted({r["step"] for r in rows if r["name"] == "train/fps"})
    assert steps[-1] == 1024 and steps == sorted(set(steps))
    # Its TensorBoard view, written by the killed process and then the resumed one, reads as the
    # registry: each metric at the registry's steps, none twice.
    assert_scalars_are_the_registrys(db, run["id"])
    again = runner.invoke(app, ["resume", run["id"], "--db", str(db)])
    assert again.exit_code == 2 and "is finished" in again.stderr


def test_resolve_config_refuses_an_rl_lr_that_no_warm_up_would_read() -> None:
    with pytest.raises(
        UserError,
        match=r"ppo.rl_lr=0.0001 is PPO's lr after an imitation warm-up.*allowed: ppo.lr, or ppo.lr_schedule",
    ):
        resolve_config("pybullet-houses", "codebook", "smoke", None, ["ppo.rl_lr=1e-4"])
    assert (
        resolve_config(
            "pybullet-houses", "codebook", "smoke", None, ["ppo.rl_lr=1e-4", "ppo.imitation_steps=64"]
        ).ppo.rl_lr
        == 1e-4
    )
    # The bench recipe's own rl_lr may go unread: turning its warm-up off is no error.
    assert (
        resolve_config(
            "pybullet-houses", "codebook", "bench", None, ["ppo.imitation_steps=0"]
        ).ppo.imitation_steps
        == 0
    )


def test_resolve_config_rejects_an_unknown_domain() -> None:
    from transfer.errors import UserError

    with pytest.raises(UserError, match="unknown domain 'habitat'"):
        resolve_config("habitat", "codebook", "smoke", None, [])


def test_a_branch_starts_from_another_runs_checkpoint_under_its_own_config(tmp_path: Path) -> None:
    """`pretrain --branch RUN:STEP`: the new run's parent is RUN, and with an lr too small to move
    anything its final weights are RUN's checkpoint at STEP: it started from them, not afresh.
    A branch the weights cannot fit, or one already past its end, is refused before any row."""
    from safetensors.torch import load_file

    db = tmp_path / "runs.db"
    base = [
        "pretrain",
        "--preset",
        "smoke",
        "--db",
        str(db),
        "--set",
        "run.eval_episodes=0",
        "--set",
        "run.checkpoint_every=128",
    ]
    assert runner.invoke(app, base).exit_code == 0
    store = RunStore.open(db)
    source = store.list_runs()[0]["id"]
    assert [c["step"] for c in store.checkpoints(source)] == [128, 256]
    result = runner.invoke(app, [*base, "--branch", f"{source}:128", "--set", "ppo.lr=1e-12"])
    assert result.exit_code == 0, result.output
    branch = next(r for r in RunStore.open(db).list_runs() if r["id"] != source)
    assert branch["parent"] == source and branch["status"] == "finished" and branch["summary"]["steps"] == 256
    steps = sorted({m["step"] for m in RunStore.open(db).metrics(branch["id"]) if m["name"] == "train/fps"})
    assert steps[0] > 128  # no update before the branch point
    at_128 = load_file(str(Path(store.checkpoints(source)[0]["path"], "model.safetensors")))
    end = load_file(str(Path(RunStore.open(db).checkpoints(branch["id"])[-1]["path"], "model.safetensors")))
    assert all(torch.allclose(at_128[k].float(), end[k].float(), atol=1e-6) for k in at_128)
    later = load_file(str(Path(store.checkpoints(source)[1]["path"], "model.safetensors")))
    # the source itself moved on
    assert not all(torch.allclose(at_128[k].float(), later[k].float(), atol=1e-6) for k in at_128)
    for args, fragment in (
        (
            ["--branch", f"{source}:128", "--model", "baseline"],
            f"--branch {source}:128: its model config differs in bottleneck; allowed: a run with this model config",
        ),
        (
            ["--branch", f"{source}:256"],
            f"--branch {source}:256: its checkpoint is at step 256, not short of ppo.total_steps=256",
        ),
        (
            ["--branch", f"{source}:100"],
            f"--branch {source}:100: no checkpoint at step 100; allowed: latest, 128, 256",
        ),
    ):
        result = runner.invoke(app, [*base, *args])
        assert result.exit_code == 2 and fragment in result.stderr and result.stderr.count("\n") == 1, (
            result.output
        )
    assert len(RunStore.open(db).list_runs()) == 2


def test_a_run_on_an_in_memory_registry_is_refused_before_its_row_exists() -> None:
    """Checkpoints live beside the registry's file, and a `:memory:` one has none: one line, no run row."""
    from transfer.errors import UserError

    store = RunStore.open(":memory:")
    with pytest.raises(UserError, match="not :memory:"):
        pretrain(load_config("smoke"), store)
    assert store.list_runs() == []
