"""Reference agents and episode play (transfer.jobs.agents, transfer.jobs.episodes), and a trained policy's
agent and loading (transfer.jobs.evaluation), each tested directly."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from domains.manifest import episode_manifest, manifest_digest
from domains.spec import GOAL_CATEGORIES
from transfer.config import load_config
from transfer.errors import UserError
from transfer.jobs import episodes, evaluation
from transfer.learn.policy import build_policy
from transfer.runs.checkpoints import save_checkpoint
from transfer.runs.store import RunStore


def test_unknown_agents_and_episode_counts_are_refused_in_one_line() -> None:
    with pytest.raises(UserError, match=r"^unknown agent 'smart'; allowed: expert, random$"):
        episodes.make_agent("smart")
    with pytest.raises(UserError, match="episodes must be at least 1, got 0"):
        episodes.evaluate("pybullet-houses", "random", episodes=0)


def test_the_expert_succeeds_and_the_same_seed_replays_the_same_episode() -> None:
    a = episodes.evaluate("pybullet-houses", "expert", "val", episodes=2, resolution=16, seed=5)
    b = episodes.evaluate("pybullet-houses", "expert", "val", episodes=2, resolution=16, seed=5)
    assert a.summary["success_rate"] == 1.0 and a.summary["episodes"] == 2
    assert [r.positions for r in a.records] == [r.positions for r in b.records]
    assert all(r.actions[-1] == 3 for r in a.records)  # each ends on Done (action 3)


def test_the_random_agent_is_seeded() -> None:
    env = episodes.open_env("pybullet-houses", "val", 16)
    try:
        runs = [
            episodes.run_episode(env, episodes.make_agent("random", seed=s), 0).actions for s in (1, 1, 2)
        ]
    finally:
        env.close()
    assert runs[0] == runs[1] != runs[2]


def test_a_policy_agent_maps_the_envs_goals_to_its_rows_by_name() -> None:
    cfg = load_config("smoke")
    agent = evaluation.PolicyAgent(build_policy(cfg), seed=0)
    subset = ("Sofa", "Bed", "Toilet")
    agent.reset(types.SimpleNamespace(domain=types.SimpleNamespace(goal_categories=subset)))
    assert agent._rows == [GOAL_CATEGORIES.index(g) for g in subset]


def test_evaluate_policy_plays_the_manifest_and_reports_code_usage() -> None:
    cfg = load_config("smoke")
    result = evaluation.evaluate_policy(build_policy(cfg), "pybullet-houses", "val", 2, cfg.domain.resolution)
    env = episodes.open_env("pybullet-houses", "val", cfg.domain.resolution)
    try:
        assert result.digest == manifest_digest(episode_manifest(env, 2))
    finally:
        env.close()
    assert len(result.records) == 2 and result.usage is not None
    assert result.usage.shape == (cfg.model.codebook_size,) and np.isclose(result.usage.sum(), 1.0)
    assert 1.0 <= result.summary["codebook/perplexity"] <= cfg.model.codebook_size


def test_an_evaluation_split_over_processes_scores_as_one_process_does() -> None:
    cfg = load_config("smoke")
    policy = build_policy(cfg)
    one = evaluation.evaluate_policy(
        policy, "pybullet-houses", "val", 3, cfg.domain.resolution, seed=4, workers=1
    )
    two = evaluation.evaluate_policy(
        policy, "pybullet-houses", "val", 3, cfg.domain.resolution, seed=4, workers=2
    )
    assert [r.actions for r in one.records] == [r.actions for r in two.records]
    assert [r.positions for r in one.records] == [r.positions for r in two.records]
    assert one.digest == two.digest
    plain = {k: v for k, v in one.summary.items() if not k.startswith("codebook/")}
    assert (
        plain == {k: v for k, v in two.summary.items() if not k.startswith("codebook/")}
        and "success_rate" in plain
    )
    assert np.allclose(one.usage, two.usage)
    # Each episode samples from its own stream: episode 2 alone plays as it did third.
    agent = evaluation.PolicyAgent(policy, seed=4)
    env = episodes.open_env("pybullet-houses", "val", cfg.domain.resolution)
    try:
        agent.seed_episode(2)
        assert episodes.run_episode(env, agent, 2).actions == one.records[2].actions
    finally:
        env.close()
    other = evaluation.evaluate_policy(policy, "pybullet-houses", "val", 3, cfg.domain.resolution, seed=5)
    assert [r.actions for r in other.records] != [r.actions for r in one.records]  # the seed still matters


def test_eval_workers_share_the_cores_and_keep_a_few_episodes_each() -> None:
    assert evaluation.eval_workers(200, cpus=2) == 2
    assert evaluation.eval_workers(200, cpus=1) == 1  # a sweep's parallel trial: one core
    assert evaluation.eval_workers(200, cpus=16) == evaluation.EVAL_WORKERS
    assert evaluation.eval_workers(evaluation.MIN_EPISODES_PER_WORKER * 2 - 1, cpus=2) == 1
    assert evaluation.eval_workers(1, cpus=2) == 1


def test_load_run_policy_returns_the_checkpointed_weights(tmp_path) -> None:
    cfg = load_config("smoke", overrides=["run.seed=3"])
    trained = build_policy(cfg)
    with torch.no_grad():
        next(trained.parameters()).add_(1.0)  # differs from a fresh build_policy
    store = RunStore.open(tmp_path / "runs.db")
    run = store.create_run("pretrain", cfg.model_dump(mode="json"), 3)
    store.add_checkpoint(
        run,
        64,
        save_checkpoint(tmp_path / "ck", 64, trained.state_dict(), {}, cfg.model_dump(mode="json"), {}),
        {},
    )
    policy, loaded_cfg, step = evaluation.load_run_policy(store, run, "latest")
    assert step == 64 and loaded_cfg == cfg
    for a, b in zip(policy.state_dict().values(), trained.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(UserError, match="no checkpoint at step 7; allowed: latest, 64"):
        evaluation.load_run_policy(store, run, "7")


KILLED_EVAL = """
from transfer.jobs import evaluation
from transfer.config import load_config
from transfer.learn.policy import build_policy
if __name__ == "__main__":
    cfg = load_config("smoke")
    evaluation.evaluate_policy(build_policy(cfg), "pybullet-houses", "val", 200, cfg.domain.resolution, workers=2)
"""


def _children(pid: int) -> set[int]:
    """Live processes whose parent is `pid`, from /proc."""
    kids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone while listed
        if int(fields[1]) == pid and fields[0] != "Z":
            kids.add(int(stat.parent.name))
    return kids


def _cpu_s(pid: int) -> float:
    """CPU seconds a process has used (utime + stime), 0 if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_killed_evaluation_leaves_no_worker_playing(tmp_path: Path) -> None:
    script = tmp_path / "killed_eval.py"
    script.write_text(KILLED_EVAL)
    proc = subprocess.Popen([sys.executable, str(script)], cwd=Path(__file__).resolve().parents[1])
    try:
        deadline = time.monotonic() + 60
        while (
            len(workers := _children(proc.pid)) < 3 and time.monotonic() < deadline
        ):  # 2 workers and the resource tracker
            time.sleep(0.2)
        assert len(workers) >= 3, "the evaluation never started its workers"
        deadline = time.monotonic() + 60
        # Playing, not still importing: starting torch and a sim costs a worker about 2 CPU s.
        while sorted(_cpu_s(w) for w in workers)[-2] < 5.0 and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        proc.kill()
        proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [w for w in workers if _alive(w)]
    for w in left:  # a failure must not leave them playing on the suite's cores
        os.kill(w, 9)
    assert not left


def test_an_error_in_the_workers_reaches_the_caller_in_one_line() -> None:
    cfg = load_config("smoke")
    with pytest.raises(UserError, match="split"):
        evaluation.evaluate_policy(
            build_policy(cfg), "pybullet-houses", "nosuch", 16, cfg.domain.resolution, workers=2
        )
    assert 2 not in evaluation._POOLS  # retired: nothing of it plays on


def test_a_negative_evaluation_seed_is_refused(tmp_path) -> None:
    cfg = load_config("smoke")
    with pytest.raises(UserError, match="seed must be at least 0, got -1"):
        evaluation.record_eval(
            RunStore.open(tmp_path / "runs.db"),
            "r-1",
            0,
            build_policy(cfg),
            "pybullet-houses",
            "val",
            2,
            16,
            seed=-1,
        )
