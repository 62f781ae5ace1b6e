"""The imitation warm-up: the sampler's teacher is the expert, the trainer clones it, then PPO takes over."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from domains.expert import NoPlan
from domains.registry import make_env
from domains.spec import GOAL_CATEGORIES
from domains.task import ACTIONS, EpisodeOptions
from transfer.config import load_config
from transfer.errors import UserError
from transfer.learn.policy import EmbCLIPPolicy
from transfer.learn.ppo.sampler import Sampler
from transfer.learn.ppo.trainer import Trainer, phase_lr
from transfer.learn.teacher import make_teacher

FACTORY = functools.partial(
    make_env, "pybullet-houses", "train", resolution=32, episodes=EpisodeOptions(episodes_per_house=4)
)


def test_acting_on_the_teachers_actions_finds_every_goal() -> None:
    sampler = Sampler(FACTORY, 3, 0, seed=0)
    sampler.reset()
    ended, successes = 0, 0
    for _ in range(400):
        batch = sampler.step(sampler.expert_actions())
        ended += int(batch.done.sum())
        successes += int(batch.success.sum())
    sampler.close()
    assert ended >= 6 and successes == ended  # the expert's plans end in a successful Done


def test_the_teacher_replans_when_another_action_was_taken() -> None:
    sampler = Sampler(FACTORY, 1, 0, seed=1)
    sampler.reset()
    env = sampler._local[0]
    first = int(sampler.expert_actions()[0])
    assert first == ACTIONS.index(env.teacher_plan().actions[0])
    other = ACTIONS.index("RotateLeft") if ACTIONS[first] != "RotateLeft" else ACTIONS.index("RotateRight")
    sampler.step(np.array([other]))
    assert int(sampler.expert_actions()[0]) == ACTIONS.index(env.teacher_plan().actions[0])
    sampler.close()


@pytest.mark.parametrize("teacher", ["expert", "explorer", "frontier"])
def test_worker_teachers_give_the_same_actions_as_local_ones(teacher: str) -> None:
    local, remote = (
        Sampler(FACTORY, 2, 0, seed=2, teacher=teacher),
        Sampler(FACTORY, 2, 2, seed=2, teacher=teacher),
    )
    local.reset(), remote.reset()
    for _ in range(30):
        a, b = local.expert_actions(), remote.expert_actions()
        assert np.array_equal(a, b)
        local.step(a), remote.step(b)
    local.close(), remote.close()


def test_the_trainer_clones_the_expert_then_switches_to_ppo() -> None:
    cfg = load_config(
        "smoke",
        overrides=[
            "ppo.workers=0",
            "ppo.num_envs=4",
            "ppo.rollout_stages=[[16,0]]",
            "ppo.imitation_steps=128",
            "ppo.epochs=4",
            "ppo.lr=1e-3",
        ],
    )
    torch.manual_seed(0)
    policy = EmbCLIPPolicy(cfg.model, GOAL_CATEGORIES, image_size=32)
    sampler = Sampler(FACTORY, 4, 0, seed=0)
    trainer = Trainer(cfg, policy, sampler)
    first = trainer.collect(16)
    assert first.imitation
    # Every action in an imitation rollout is the expert's: replay it on a twin sampler's teachers.
    twin = Sampler(FACTORY, 4, 0, seed=0)
    twin.reset()
    for t in range(16):
        expert = twin.expert_actions()
        assert np.array_equal(first.actions[t].numpy(), expert)
        twin.step(expert)
    twin.close()
    stats: list = []
    losses = [trainer.update(first)["losses/imitation"] for _ in range(3)]
    assert losses[-1] < losses[0]  # cloning the same rollout lowers its loss
    trainer.run(256, on_update=stats.append)
    flags = [s.metrics["train/imitation"] for s in stats]
    assert flags[0] == 1.0 and flags[-1] == 0.0 and "losses/imitation" not in stats[-1].metrics
    assert "losses/imitation" in stats[0].metrics
    # The beta logged is the one the rollout used: it started at step 64 of a 128-step warm-up.
    assert stats[0].metrics["train/expert_beta"] == 0.5
    assert all(
        0.0 <= s.metrics["losses/expert_agreement"] <= 1.0
        for s in stats
        if "losses/expert_agreement" in s.metrics
    )
    sampler.close()


def _small_trainer(*overrides: str) -> tuple[Trainer, Sampler]:
    """A trainer on 2 in-process envs, 16-step rollouts and a 32-step warm-up (one rollout), plus `overrides`."""
    cfg = load_config(
        "smoke",
        overrides=[
            "ppo.workers=0",
            "ppo.num_envs=2",
            "ppo.rollout_stages=[[16,0]]",
            "ppo.imitation_steps=32",
            *overrides,
        ],
    )
    torch.manual_seed(0)
    sampler = Sampler(FACTORY, 2, 0, seed=0)
    return Trainer(cfg, EmbCLIPPolicy(cfg.model, GOAL_CATEGORIES, image_size=32), sampler), sampler


def test_kickstarting_asks_the_teacher_at_every_step_even_in_the_critic_warm_up() -> None:
    """The searching teachers' per-episode state (rooms visited, goal seen) moves only when they are
    asked, so skipping the critic warm-up's unread labels would leave it stale for the episodes
    that run on into PPO."""
    trainer, sampler = _small_trainer("ppo.kickstart_coef=0.5", "ppo.critic_warmup_steps=32")
    asked: list[int] = []
    real = sampler.expert_actions
    sampler.expert_actions = lambda group=None: asked.append(trainer.step) or real(group)  # type: ignore[method-assign]
    for _ in range(3):  # warm-up (DAgger), critic warm-up, PPO: 32 steps each (2 envs x 16)
        trainer.update(trainer.collect(16))
    sampler.close()
    assert asked == [0] * 16 + [32] * 16 + [64] * 16  # each rollout's 16 steps, one group, at its start step


def test_kickstarting_without_a_warm_up_labels_every_rollout_from_the_first_step() -> None:
    """A kickstarted adaptation: no imitation warm-up, the teacher labels PPO's first rollout and
    never acts, and the cross-entropy to it joins PPO's loss."""
    trainer, sampler = _small_trainer("ppo.imitation_steps=0", "ppo.kickstart_coef=0.5")
    asked: list[int] = []
    real = sampler.expert_actions
    sampler.expert_actions = lambda group=None: asked.append(trainer.step) or real(group)  # type: ignore[method-assign]
    ro = trainer.collect(16)
    metrics = trainer.update(ro)
    sampler.close()
    assert not ro.imitation and asked == [0] * 16
    assert "losses/kickstart" in metrics and "losses/imitation" not in metrics
    plain, sampler = _small_trainer("ppo.imitation_steps=0")  # the paper: no teacher is asked, no such loss
    plain.sampler.expert_actions = lambda group=None: pytest.fail("the teacher was asked")  # type: ignore[method-assign]
    assert "losses/kickstart" not in plain.update(plain.collect(16))
    sampler.close()


def test_ppo_gets_its_own_lr_once_the_warm_up_is_over() -> None:
    trainer, sampler = _small_trainer("ppo.lr=1e-3", "ppo.rl_lr=2e-4")
    cfg = trainer.cfg
    stats: list = []
    trainer.run(64, on_update=stats.append)
    sampler.close()
    assert [(s.metrics["train/imitation"], s.metrics["train/lr"]) for s in stats] == [
        (1.0, 1e-3),
        (0.0, 2e-4),
    ]
    # unset: one lr throughout
    assert phase_lr(cfg.ppo.model_copy(update={"rl_lr": None}), imitation=False, start_step=32) == 1e-3


def test_an_lr_schedule_drops_the_lr_from_the_first_rollout_that_begins_at_its_step() -> None:
    trainer, sampler = _small_trainer("ppo.lr=1e-3", "ppo.rl_lr=2e-4", "ppo.lr_schedule=[[64,5e-5]]")
    stats: list = []
    trainer.run(128, on_update=stats.append)
    sampler.close()
    # rollouts begin at 0 (the warm-up), 32, 64 and 96: the schedule acts from the one at 64 on
    assert [s.metrics["train/lr"] for s in stats] == [1e-3, 2e-4, 5e-5, 5e-5]
    ppo = load_config("smoke", overrides=["ppo.lr=1e-3", "ppo.lr_schedule=[[100,4e-4],[200,1e-4]]"]).ppo
    assert [phase_lr(ppo, imitation=False, start_step=s) for s in (0, 99, 100, 199, 200, 10**9)] == [
        1e-3,
        1e-3,
        4e-4,
        4e-4,
        1e-4,
        1e-4,
    ]
    # imitation keeps ppo.lr whatever the schedule says
    assert phase_lr(ppo, imitation=True, start_step=500) == 1e-3
    # rl_lr is PPO's lr after a warm-up: without one (an adaptation keeps its source's keys) ppo.lr rules.
    assert (
        phase_lr(
            load_config("smoke", overrides=["ppo.lr=1e-3", "ppo.rl_lr=2e-4"]).ppo,
            imitation=False,
            start_step=0,
        )
        == 1e-3
    )


@pytest.mark.parametrize(
    ("schedule", "problem"),
    [
        ("[[100,1e-4],[100,2e-4]]", "strictly increasing"),
        ("[[200,1e-4],[100,2e-4]]", "strictly increasing"),
        ("[[-1,1e-4]]", "at least 0"),
        ("[[100,1.5]]", "(0, 1)"),
    ],
)
def test_a_bad_lr_schedule_is_refused_naming_the_rule(schedule: str, problem: str) -> None:
    with pytest.raises(UserError, match="lr_schedule") as err:
        load_config("smoke", overrides=[f"ppo.lr_schedule={schedule}"])
    assert problem in str(err.value)


def test_kickstarting_labels_ppos_rollouts_with_the_teacher_that_no_longer_acts() -> None:
    trainer, sampler = _small_trainer("ppo.kickstart_coef=0.5")
    rollouts = []
    for _ in range(2):  # the warm-up's one (2 envs x 16 steps), then PPO's first
        rollouts.append(trainer.collect(16))
        metrics = trainer.update(rollouts[-1])
    sampler.close()
    assert [ro.imitation for ro in rollouts] == [True, False]
    assert (
        "losses/kickstart" in metrics
        and "losses/imitation" not in metrics
        and 0 <= metrics["losses/expert_agreement"] <= 1
    )
    # PPO's labels are the teacher's at the states the policy's own actions led to (a twin sampler
    # stepping the same actions is asked the same), and the policy acted, not the teacher.
    twin = Sampler(FACTORY, 2, 0, seed=0)
    twin.reset()
    for ro in rollouts:
        for t in range(16):
            labels = twin.expert_actions()
            if not ro.imitation:
                assert np.array_equal(labels, ro.expert[t].numpy())
            twin.step(ro.actions[t].numpy())
    twin.close()
    assert (rollouts[1].actions != rollouts[1].expert).any()
    # off unless asked: the paper
    assert load_config("smoke", overrides=["ppo.imitation_steps=32"]).ppo.kickstart_coef == 0.0


def test_a_critic_warm_up_after_imitation_moves_only_the_critic() -> None:
    trainer, sampler = _small_trainer("ppo.critic_warmup_steps=64", "ppo.lr=1e-3")
    policy = trainer.policy
    stats: list = []
    snapshots: dict[int, dict[str, torch.Tensor]] = {}

    def record(s) -> None:
        stats.append(s)
        snapshots[s.step] = {k: v.detach().clone() for k, v in policy.state_dict().items()}

    trainer.run(32 + 64 + 32, on_update=record)
    sampler.close()
    phases = [(s.step, s.metrics["train/imitation"], s.metrics["train/critic_only"]) for s in stats]
    assert phases == [(32, 1.0, 0.0), (64, 0.0, 1.0), (96, 0.0, 1.0), (128, 0.0, 0.0)]
    before, after = snapshots[32], snapshots[96]  # across the two critic-only updates
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert moved == {"critic.weight", "critic.bias"}
    # PPO moves the actor again
    assert any(not torch.equal(after[k], snapshots[128][k]) for k in after if k.startswith("actor"))


def test_stop_labels_are_the_envs_would_succeed_and_reach_the_rollout() -> None:
    """With label_stops the sampler labels every observation with would_succeed(): on the expert's way,
    false until the state where its Done succeeds, true there; the trainer stores them per step."""
    sampler = Sampler(FACTORY, 2, 0, seed=3)
    sampler.configure(label_stops=True)
    sampler.reset()
    assert not sampler.reset_labels.any()  # starts are out of reach
    seen = []
    for _ in range(300):
        actions = sampler.expert_actions()
        labels_before = [env.would_succeed() for env in sampler._local]
        batch = sampler.step(actions)
        seen += [(bool(a == ACTIONS.index("Done")), lb) for a, lb in zip(actions, labels_before)]
        assert batch.label.tolist() == [env.would_succeed() for env in sampler._local]
    sampler.close()
    dones = [lb for is_done, lb in seen if is_done]
    assert dones and all(dones)  # every expert Done was taken in a state labelled true
    assert sum(lb for _, lb in seen) < len(seen) / 2

    cfg = load_config("smoke", overrides=["ppo.stop_aux_coef=1.0", "ppo.workers=0"])
    policy = EmbCLIPPolicy(cfg.model, GOAL_CATEGORIES, image_size=cfg.domain.resolution)
    trainer = Trainer(
        cfg,
        policy,
        Sampler(functools.partial(make_env, "pybullet-houses", "train", resolution=32), 4, 0, seed=0),
    )
    ro = trainer.collect(16)
    assert ro.labels.shape == (16, 4) and set(ro.labels.unique().tolist()) <= {0.0, 1.0}
    metrics = trainer.update(ro)
    assert "losses/stop_aux" in metrics and np.isfinite(metrics["losses/stop_aux"])
    trainer.sampler.close()


def test_view_labels_are_the_envs_goal_in_view_and_train_a_head_the_agent_does_not_keep() -> None:
    """ppo.goal_aux_coef: each state's VIEW_BIT is env.goal_in_view() (beside the stop bit); the
    trainer's head learns from them through the goal-conditioned embedding, round-trips through a
    checkpoint's extra state, and is not in the policy's weights."""
    from transfer.learn.ppo.sampler import STOP_BIT, VIEW_BIT

    sampler = Sampler(functools.partial(make_env, "pybullet-houses", "train", resolution=32), 2, 0, seed=0)
    sampler.configure(label_stops=True, label_views=True)
    sampler.reset()
    bits = []
    for _ in range(200):
        actions = sampler.expert_actions()
        batch = sampler.step(actions)
        want = [
            (STOP_BIT if env.would_succeed() else 0) | (VIEW_BIT if env.goal_in_view() else 0)
            for env in sampler._local
        ]
        assert batch.label.tolist() == want
        bits += want
    sampler.close()
    assert all(b & VIEW_BIT for b in bits if b & STOP_BIT)  # Done succeeds only with the goal in view
    assert 0 < sum(1 for b in bits if b & VIEW_BIT) < len(bits)

    cfg = load_config("smoke", overrides=["ppo.goal_aux_coef=1.0", "ppo.workers=0"])
    torch.manual_seed(0)
    policy = EmbCLIPPolicy(cfg.model, GOAL_CATEGORIES, image_size=cfg.domain.resolution)
    trainer = Trainer(
        cfg,
        policy,
        Sampler(functools.partial(make_env, "pybullet-houses", "train", resolution=32), 4, 0, seed=0),
    )
    assert trainer.goal_head is not None and not any(k.startswith("goal_head") for k in policy.state_dict())
    ro = trainer.collect(16)
    assert ro.views.shape == (16, 4) and set(ro.views.unique().tolist()) <= {0.0, 1.0}
    before = {k: v.clone() for k, v in trainer.goal_head.state_dict().items()}
    combiner = [p.detach().clone() for p in policy.combiner.parameters()]
    metrics = trainer.update(ro)
    assert np.isfinite(metrics["losses/goal_aux"]) and 0.0 <= metrics["losses/goal_aux_balanced_acc"] <= 1.0
    assert not torch.equal(before["weight"], trainer.goal_head.weight)
    assert any(not torch.equal(a, b) for a, b in zip(combiner, policy.combiner.parameters()))
    extra, opt_state = trainer.state(), trainer.opt.state_dict()
    trainer.sampler.close()

    other = Trainer(
        cfg,
        EmbCLIPPolicy(cfg.model, GOAL_CATEGORIES, image_size=cfg.domain.resolution),
        Sampler(functools.partial(make_env, "pybullet-houses", "train", resolution=32), 4, 0, seed=0),
    )
    other.load_state(extra, opt_state)
    assert other.goal_head is not None
    assert all(
        torch.equal(a, b)
        for a, b in zip(other.goal_head.state_dict().values(), trainer.goal_head.state_dict().values())
    )
    other.sampler.close()


@pytest.mark.parametrize("searcher", ["explorer", "frontier"])
def test_the_searching_teachers_find_every_goal_after_searching_for_it(searcher: str) -> None:
    """Acted on, an exploring teacher succeeds in every episode, but walks further than the
    map-knowing expert: it searches before it heads for the goal."""
    env = make_env("pybullet-houses", "val", resolution=32)
    lengths: dict[str, list[int]] = {"expert": [], searcher: []}
    for name in lengths:
        for seed in range(8):
            env.reset(seed=seed)
            teacher, done = make_teacher(name), False
            while not done:
                _, _, term, trunc, _ = env.step(teacher.action(env))
                done = term or trunc
            assert env.episode.success, (name, seed)
            lengths[name].append(env.episode.steps)
    env.close()
    assert sum(lengths[searcher]) > 1.3 * sum(lengths["expert"]), lengths
    # never shorter than the shortest
    assert all(x >= e for x, e in zip(lengths[searcher], lengths["expert"]))


@pytest.mark.parametrize("searcher", ["explorer", "frontier"])
def test_the_searching_teachers_do_not_know_where_the_goal_is_until_they_see_it(searcher: str) -> None:
    """The same house and start with another goal category: until one of the two goals has been
    in view, an exploring teacher takes the very same actions (the expert would head two ways at once)."""
    env = make_env("pybullet-houses", "val", resolution=32)
    compared = 0
    for seed in range(60):
        if compared == 3:
            break
        env.reset(seed=seed)
        goals = [g for g in env.scene.instances if g in env.domain.goal_categories]
        if len(goals) < 2:
            continue
        prefixes, experts = [], []
        for goal in goals[:2]:
            env.reset(seed=seed)
            env.episode.goal = goal
            if env.goal_in_view():
                break
            experts.append(env.teacher_plan().actions[:6])
            teacher, actions = make_teacher(searcher), []
            while not env.goal_in_view() and len(actions) < 200:
                a = teacher.action(env)
                actions.append(a)
                env.step(a)
            prefixes.append(actions)
        if len(prefixes) == 2 and experts[0] != experts[1] and min(map(len, prefixes)) >= 6:
            n = min(map(len, prefixes))
            assert prefixes[0][:n] == prefixes[1][:n], seed
            compared += 1
    env.close()
    assert compared >= 3  # the property was put to the test, where the expert's paths part at once


class _Hidden:
    """A view of an object without some of its attributes: reading one while `allowed()` is
    false fails the test."""

    def __init__(
        self,
        inner: object,
        hidden: tuple[str, ...],
        scene_hidden: tuple[str, ...] = (),
        allowed=lambda: False,
    ) -> None:
        self._inner, self._hidden, self._scene_hidden, self._allowed = inner, hidden, scene_hidden, allowed

    def __getattr__(self, name: str) -> object:
        if name in self._hidden and not self._allowed():
            raise AssertionError(f"the teacher read {name}")
        value = getattr(self._inner, name)
        return _Hidden(value, self._scene_hidden, allowed=self._allowed) if name == "scene" else value


def test_the_frontier_teacher_reads_no_room_layout_and_no_goal_while_it_searches() -> None:
    """While it searches it reads neither the house (its rooms) nor the goal's instances, fields
    or plans: only its pose, its motion and what its camera showed. It stops searching when the
    goal shows, or, rarely, when no frontier is left (then the expert leads: at most 2 of these
    20 episodes). The room explorer, given the same view, fails at its first step."""
    env = make_env("pybullet-houses", "val", resolution=32)
    current: list = []
    blind = _Hidden(
        env,
        ("teacher_plan", "expert_plan", "would_succeed"),
        ("house", "instances", "goal_field", "distance"),
        allowed=lambda: not current[-1].searching,
    )
    walked, gave_up_searching = 0, 0
    for seed in range(20):
        env.reset(seed=seed)
        current.append(make_teacher("frontier"))
        while not env.goal_in_view() and env.episode.steps < 300:
            env.step(current[-1].action(blind))
            walked += 1
        gave_up_searching += int(not current[-1].searching and not env.goal_in_view())
    for seed in range(100):
        env.reset(seed=seed)
        if not env.goal_in_view():
            break
    current.append(make_teacher("explorer"))
    current[-1].searching = True  # the explorer has no such state: it is always held to the rule
    with pytest.raises(AssertionError, match="the teacher read house"):
        current[-1].action(blind)
    env.close()
    assert walked > 100  # the searches were long enough to put the property to the test
    assert gave_up_searching <= 2


def test_the_frontier_teacher_never_walks_to_a_frontier_it_gave_up() -> None:
    """A frontier reached but not seen past, or too long on the way, is given up; no later target
    may overlap it (in the train episodes below, several are)."""
    env = make_env("pybullet-houses", "train", resolution=32)
    gave_up, targets = 0, 0
    for seed in range(12):
        env.reset(seed=seed)
        teacher, done, last = make_teacher("frontier"), False, None
        while not done:
            a = teacher.action(env)
            target = teacher._target  # type: ignore[union-attr]  # the frontier teacher's own state, read to check it
            if target is not None and target is not last:
                targets += 1
                assert not (target & teacher.given_up).any(), seed  # type: ignore[union-attr]
            last = target
            _, _, term, trunc, _ = env.step(a)
            done = term or trunc
        gave_up += int(teacher.given_up.any())  # type: ignore[union-attr]
    env.close()
    assert gave_up >= 2 and targets > 20, (gave_up, targets)


def test_an_unknown_teacher_is_refused_with_the_allowed_names() -> None:
    with pytest.raises(ValueError, match="unknown teacher 'oracle'; allowed: expert, explorer, frontier"):
        Sampler(FACTORY, 1, 0, seed=0, teacher="oracle")
    with pytest.raises(UserError, match="teacher"):
        load_config("smoke", overrides=["ppo.teacher=oracle"])


def test_after_a_failed_search_the_teacher_says_done_for_the_rest_of_the_episode(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A search that finds no view of the goal is not repeated in that episode (each one is up to
    two 300k-expansion A* runs); the next episode is searched again."""
    env = FACTORY()
    env.reset(seed=0)
    real, calls = env.teacher_plan, []

    def failing():
        calls.append(env.episode)
        raise NoPlan("no view of the goal")

    monkeypatch.setattr(env, "teacher_plan", failing)
    teacher = make_teacher("expert")
    done = ACTIONS.index("Done")
    assert teacher.action(env) == done and len(calls) == 1
    for _ in range(3):  # the agent goes on instead of taking the offered Done
        env.step(ACTIONS.index("RotateLeft"))
        assert teacher.action(env) == done
    assert len(calls) == 1
    monkeypatch.setattr(env, "teacher_plan", real)
    env.reset(seed=1)
    assert teacher.action(env) == ACTIONS.index(real().actions[0])  # a new episode: searched again
    env.close()
