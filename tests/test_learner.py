"""The learner check: PPO + GRU + episode masks solve a task that needs memory, in seconds."""

from __future__ import annotations

import os

import torch

from transfer.config import load_config, rollout_length
from transfer.learn.policy import EmbCLIPPolicy
from transfer.learn.ppo.cue_env import make_cue_env
from transfer.learn.ppo.sampler import Sampler
from transfer.learn.ppo.trainer import Trainer


def test_rollout_length_follows_the_warm_up_stages() -> None:
    stages = ((32, 100), (64, 50), (128, 0))
    assert [rollout_length(stages, s) for s in (0, 99, 100, 149, 150, 10**9)] == [32, 32, 64, 64, 128, 128]


def test_ppo_with_a_gru_learns_a_memory_task() -> None:
    """The cue is shown only on the first frame; a memoryless policy earns 0.5 an episode."""
    cfg = load_config(
        None,
        overrides=[
            "model.backbone=random_cnn",
            "model.bottleneck=none",
            "model.hidden=32",
            "ppo.num_envs=16",
            "ppo.workers=0",
            "ppo.rollout_stages=[[16,0]]",
            "ppo.lr=1e-3",
            "ppo.minibatches=2",
        ],
    )
    torch.manual_seed(0)
    trainer = Trainer(
        cfg, EmbCLIPPolicy(cfg.model, ["cue"], image_size=16), Sampler(make_cue_env, 16, 0, seed=0)
    )
    # Within 70 updates, checked every 5: the suite stops as soon as the task is learnt.
    for updates in range(5, 71, 5):
        trainer.run(16 * 16 * updates)
        if trainer.episode_metrics()["train/episode_return"] >= 0.9:
            break
    assert trainer.episode_metrics()["train/episode_return"] >= 0.9, trainer.updates


def test_sampler_workers_start_without_the_learners_never_purge_allocator_setting(monkeypatch) -> None:
    # dirty_decay_ms:-1 made SAPIEN workers grow to 12 GB (OOM) in a demo adaptation; workers must not inherit it.
    from transfer.learn.ppo.sampler import _allocator_decay_on

    monkeypatch.setenv("MALLOC_CONF", "dirty_decay_ms:-1,muzzy_decay_ms:-1")
    with _allocator_decay_on():
        assert "MALLOC_CONF" not in os.environ
    assert os.environ["MALLOC_CONF"] == "dirty_decay_ms:-1,muzzy_decay_ms:-1"


def test_a_rollout_collected_group_by_group_is_each_envs_own_consistent_sequence() -> None:
    """Two worker groups, stepped in turn: replaying the rollout's actions in one process gives the
    same rewards and ends, and the policy run over the recorded inputs gives the recorded values."""
    import functools

    import numpy as np

    from domains.registry import make_env
    from domains.task import EpisodeOptions
    from transfer.learn.policy import build_policy

    cfg = load_config("smoke", overrides=["ppo.workers=2", "ppo.num_envs=4", "model.bottleneck=codebook"])
    factory = functools.partial(
        make_env, "pybullet-houses", "train", resolution=32, episodes=EpisodeOptions(episodes_per_house=2)
    )
    sampler = Sampler(factory, 4, 2, seed=3)
    assert sampler.groups == [(0, 2), (2, 4)]
    trainer = Trainer(cfg, build_policy(cfg), sampler)
    trainer.policy.eval()  # no codebook dropout: the recorded values are reproducible
    try:
        ro = trainer.collect(24)
    finally:
        sampler.close()
    assert ro.dones.sum() > 0  # episodes ended inside the rollout (an untrained agent calls Done often)
    local = Sampler(factory, 4, 0, seed=3)
    local.reset()
    try:
        for t in range(24):
            batch = local.step(ro.actions[t].numpy())
            assert np.allclose(batch.reward, ro.rewards[t].numpy()) and np.array_equal(
                batch.done, ro.dones[t].numpy() > 0
            ), f"step {t}"
    finally:
        local.close()
    with torch.no_grad():
        out = trainer.policy(ro.obs, ro.goal, ro.prev_action, ro.hidden0, ro.masks)
    torch.testing.assert_close(out.value, ro.values[:24], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(
        torch.log_softmax(out.logits, -1).gather(-1, ro.actions[..., None]).squeeze(-1),
        ro.logp,
        rtol=1e-4,
        atol=1e-4,
    )


def test_a_sampler_refuses_to_mix_up_a_pending_steps_reply() -> None:
    import functools

    import numpy as np
    import pytest

    from domains.registry import make_env

    sampler = Sampler(functools.partial(make_env, "pybullet-houses", "train", resolution=16), 2, 2, seed=0)
    try:
        sampler.reset()
        sampler.step_async(0, np.array([1]))
        with pytest.raises(RuntimeError, match="in flight"):
            sampler.step_async(0, np.array([1]))
        with pytest.raises(RuntimeError, match="in flight"):
            sampler.expert_actions(0)  # its reply would be read as the step's
        with pytest.raises(RuntimeError, match="in flight"):
            sampler.step(np.array([1, 1]))
        with pytest.raises(RuntimeError, match="no step in flight"):
            sampler.step_wait(1)
        assert sampler.step_wait(0).rgb.shape == (1, 16, 16, 3)
        sampler.step_async(1, np.array([2]))
    finally:
        sampler.close()  # with group 1's step unread: close reads it first and still shuts down
    assert sampler._procs == []
