"""`transfer adapt` end to end: a real smoke pretrain in PyBullet, real PPO in SAPIEN scenes,
checkpoints compared tensor by tensor, bad input refused before any run row exists.

Speed on a 2-core machine: adapt runs train in this process (`ppo.workers=0`) with one torch
thread (OpenMP's spin-waiting threads otherwise starve lavapipe's render threads: ~25 s an adapt
instead of ~2 s), and one SAPIEN env stays open for the module, because SAPIEN rebuilds its
Vulkan device (~5 s) every time the last scene of a process is closed.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
import torch
from registries import copy_registry
from typer.testing import CliRunner

from adapters.errors import AdaptError
from adapters.freeze import changed, parse_freeze, snapshot
from adapters.goals import goal_pruning, prune_rows
from cli import app
from domains.registry import domain_spec, make_env
from domains.spec import GOAL_CATEGORIES
from transfer.jobs.adaptation import build_adapted, plan_adaptation
from transfer.jobs.evaluation import load_run_policy
from transfer.learn.policy import GROUPS
from transfer.requests import AdaptRequest
from transfer.runs.checkpoints import load_checkpoint, save_checkpoint
from transfer.runs.folders import checkpoint_dir
from transfer.runs.store import RunStore

runner = CliRunner()
TARGET = ("Bed", "Chair", "HousePlant", "Sofa", "Television", "Toilet")
FAST = ["--preset", "smoke", "--set", "ppo.workers=0"]


@pytest.fixture(scope="module")
def warm_renderer():
    env = make_env("sapien-scenes", "val", resolution=32)
    env.reset(seed=0)
    yield
    env.close()


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory, one_thread) -> tuple[Path, str]:
    """One finished smoke pretrain (codebook model) shared by the module: (db, run id)."""
    db = tmp_path_factory.mktemp("adapt") / "runs.db"
    result = runner.invoke(app, ["pretrain", "--preset", "smoke", "--db", str(db)])
    assert result.exit_code == 0, result.output
    (run,) = RunStore.open(db).list_runs("pretrain")
    assert run["status"] == "finished"
    return db, run["id"]


def _adapt(db: Path, source: str, *args: str) -> str:
    """Run `transfer adapt` and return the one adapt run it created."""
    before = {r["id"] for r in RunStore.open(db).list_runs()}
    result = runner.invoke(app, ["adapt", "--from", source, *FAST, "--db", str(db), *args])
    assert result.exit_code == 0, result.output
    new = [r for r in RunStore.open(db).list_runs("adapt") if r["id"] not in before]
    assert len(new) == 1, new
    return new[0]["id"]


def _final_state(store: RunStore, run: str) -> dict[str, torch.Tensor]:
    cks = store.checkpoints(run)
    assert cks, f"run {run} has no checkpoint"
    return load_checkpoint(cks[-1]["path"]).model_state


def _row_of(name: str) -> int:
    return GOAL_CATEGORIES.index(name)


# --- freezing -----------------------------------------------------------------------------------


def test_frozen_groups_are_bit_identical_after_adaptation(source: tuple[Path, str], warm_renderer) -> None:
    db, src = source
    run = _adapt(db, src, "--freeze", "policy,codebook")
    store = RunStore.open(db)
    row = store.get(run)
    assert (
        row["status"] == "finished"
        and row["parent"] == src
        and row["config"]["domain"]["name"] == "sapien-scenes"
    )
    adapt = row["config"]["adapt"]
    assert adapt["source"] == src and adapt["checkpoint"] == store.checkpoints(src)[-1]["step"]
    assert adapt["frozen"] == ["backbone", "codebook", "policy"] and adapt["trainable"] == [
        "adaptation",
        "scorer",
    ]

    before, after = _final_state(store, src), _final_state(store, run)
    policy, _, _ = load_run_policy(store, run)
    groups = policy.parameter_groups()
    for group in ("backbone", "codebook", "policy"):
        assert groups[group], group
        for name in groups[group]:
            assert torch.equal(after[name], before[name]), f"frozen {group} tensor {name} changed"
    # goal_embed is pruned (16 -> 6 rows), so it is compared by name in the pruning tests.
    moved = [
        n for n in groups["adaptation"] if n != "goal_embed.weight" and not torch.equal(after[n], before[n])
    ]
    assert moved, "no adaptation tensor changed: the comparison above proves nothing"

    s = row["summary"]
    assert s["adapt/frozen_identical"] is True
    assert s["adapt/frozen_tensors"] == sum(len(groups[g]) for g in ("backbone", "codebook", "policy"))
    params = dict(policy.named_parameters())
    for group, names in groups.items():
        n = sum(params[name].numel() for name in names)
        frozen = group not in ("adaptation", "scorer")  # --freeze policy,codebook: the caption's reading
        assert (s[f"params/{group}/trainable"], s[f"params/{group}/frozen"]) == (
            (0, n) if frozen else (n, 0)
        ), group
    total = sum(s[f"params/{g}/{k}"] for g in GROUPS for k in ("trainable", "frozen"))
    assert total == sum(p.numel() for p in policy.parameters())


def test_freeze_none_finetunes_policy_and_codebook_but_not_the_backbone(
    source: tuple[Path, str], warm_renderer
) -> None:
    db, src = source
    run = _adapt(db, src, "--freeze", "none")
    store = RunStore.open(db)
    row = store.get(run)
    assert row["config"]["adapt"]["frozen"] == ["backbone"]
    assert row["config"]["adapt"]["trainable"] == ["adaptation", "scorer", "codebook", "policy"]
    before, after = _final_state(store, src), _final_state(store, run)
    groups = load_run_policy(store, run)[0].parameter_groups()
    for name in groups["backbone"]:
        assert torch.equal(after[name], before[name]), f"backbone tensor {name} changed"
    for group in ("policy", "codebook"):
        still = [n for n in groups[group] if torch.equal(after[n], before[n])]
        assert not still, f"{group} tensors never trained: {still}"
    assert row["summary"]["adapt/frozen_identical"] is True
    assert row["summary"]["adapt/frozen_tensors"] == len(groups["backbone"])
    assert row["summary"]["params/policy/frozen"] == 0 and row["summary"]["params/policy/trainable"] > 0


def test_changed_compares_bits() -> None:
    layer = torch.nn.Linear(2, 2)
    with torch.no_grad():
        layer.bias.copy_(torch.tensor([0.0, float("nan")]))
    before = snapshot(layer, ["weight", "bias"])
    assert changed(layer, before) == []  # NaN == NaN bit for bit
    with torch.no_grad():
        layer.bias[0] = -0.0  # equal as a float, not as bits
    assert changed(layer, before) == ["bias"]


def test_parse_freeze_names_groups_and_keeps_the_backbone_frozen() -> None:
    assert parse_freeze("policy,codebook", GROUPS).frozen == ("backbone", "codebook", "policy")
    assert parse_freeze("none", GROUPS).trainable == ("adaptation", "scorer", "codebook", "policy")
    # the codebook's scorer trains with the adaptation module unless frozen by name (the text's reading)
    assert parse_freeze("policy,codebook", GROUPS).trainable == ("adaptation", "scorer")
    assert parse_freeze("policy,codebook,scorer", GROUPS).trainable == ("adaptation",)
    assert parse_freeze("none", GROUPS, unfreeze=["backbone"]).frozen == ()
    with pytest.raises(
        AdaptError,
        match=r"unknown group 'gru'; allowed: backbone, adaptation, scorer, codebook, policy or none",
    ):
        parse_freeze("policy,gru", GROUPS)
    with pytest.raises(AdaptError, match="both frozen and unfrozen"):
        parse_freeze("backbone", GROUPS, unfreeze=["backbone"])


# --- goal pruning -------------------------------------------------------------------------------


def test_goal_pruning_maps_rows_by_name_in_the_targets_order() -> None:
    target = ("Toilet", "Bed", "Mug")
    p = goal_pruning(GOAL_CATEGORIES, target)
    assert p.rows == (_row_of("Toilet"), _row_of("Bed"), _row_of("Mug"))
    assert p.kept == target and p.dropped == tuple(g for g in GOAL_CATEGORIES if g not in target)
    weight = torch.arange(len(GOAL_CATEGORIES) * 3, dtype=torch.float32).view(-1, 3)
    pruned = prune_rows(weight, p)
    assert pruned.shape == (3, 3)
    for i, name in enumerate(target):
        assert torch.equal(pruned[i], weight[_row_of(name)])
    pruned[0] += 1  # a copy, not a view of the source weights
    assert torch.equal(weight[_row_of("Toilet")], torch.arange(3) + 3.0 * _row_of("Toilet"))


def test_goal_pruning_refuses_a_category_the_agent_never_learned() -> None:
    with pytest.raises(
        AdaptError, match=r"target goal 'Piano' unknown to the pretrained agent; it knows: AlarmClock, Apple"
    ):
        goal_pruning(GOAL_CATEGORIES, ("Bed", "Piano"))


def test_plan_prunes_the_goal_embedder_to_the_targets_six_by_name(source: tuple[Path, str]) -> None:
    db, src = source
    store = RunStore.open(db)
    source_policy = load_run_policy(store, src)[0]
    assert source_policy.goal_names == list(GOAL_CATEGORIES)
    src_rows = _final_state(store, src)["goal_embed.weight"]
    plan = plan_adaptation(store, AdaptRequest(src, "sapien-scenes", "policy,codebook", preset="smoke"))
    assert plan.cfg.adapt.goals_dropped == tuple(g for g in GOAL_CATEGORIES if g not in TARGET)
    policy, counts = build_adapted(plan)
    assert domain_spec("sapien-scenes").goal_categories == TARGET
    assert policy.goal_names == list(TARGET)
    assert policy.goal_embed.weight.shape == (6, src_rows.shape[1])
    for i, name in enumerate(TARGET):
        assert torch.equal(policy.goal_embed.weight[i].detach(), src_rows[_row_of(name)]), name
    assert counts["adaptation"]["trainable"] == sum(
        p.numel() for n, p in policy.named_parameters() if n in policy.parameter_groups()["adaptation"]
    )


def test_adapted_run_keeps_each_target_goals_row(source: tuple[Path, str], warm_renderer) -> None:
    """With the adaptation module frozen, the trained run's goal rows are still the source's, by name."""
    db, src = source
    run = _adapt(db, src, "--freeze", "adaptation")
    store = RunStore.open(db)
    policy = load_run_policy(store, run)[0]
    assert policy.goal_names == list(TARGET)
    rows, src_rows = (
        _final_state(store, run)["goal_embed.weight"],
        _final_state(store, src)["goal_embed.weight"],
    )
    assert rows.shape[0] == 6
    for i, name in enumerate(TARGET):
        assert torch.equal(rows[i], src_rows[_row_of(name)]), name


# --- bad input ----------------------------------------------------------------------------------


def _n_runs(db: Path) -> int:
    return len(RunStore.open(db).list_runs())


def _fails_cleanly(db: Path, args: list[str], *fragments: str) -> None:
    before = _n_runs(db)
    result = runner.invoke(app, ["adapt", *FAST, "--db", str(db), *args])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in result.output, (
        result.stderr
    )
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert _n_runs(db) == before, "a refused adapt left a run row"


@pytest.mark.parametrize(
    "args, fragments",
    [
        (
            ["--freeze", "policy,decoder"],
            ["unknown group 'decoder'", "allowed: backbone, adaptation, scorer, codebook, policy or none"],
        ),
        (
            ["--freeze", ","],
            [
                "--freeze is empty; allowed: none or a comma list of backbone, adaptation, scorer, codebook, policy"
            ],
        ),
        (
            ["--unfreeze", "gru"],
            ["--unfreeze: unknown group 'gru'; allowed: backbone, adaptation, scorer, codebook, policy"],
        ),
        (["--set", "model.hidden=32"], ["model.* and domain.resolution come from the pretrained run"]),
        (["--set", "domain.resolution=64"], ["model.* and domain.resolution come from the pretrained run"]),
        (["--set", "ppo.lrr=1e-4"], ["unknown config key 'ppo.lrr'; allowed in ppo:"]),
        (["--domain", "habitat"], ["unknown domain 'habitat'; allowed: pybullet-houses, sapien-scenes"]),
        (["--preset", "huge"], ["unknown preset 'huge'; allowed: smoke, demo, bench, paper"]),
    ],
)
def test_bad_options_exit_2_before_any_run(
    source: tuple[Path, str], args: list[str], fragments: list[str]
) -> None:
    db, src = source
    _fails_cleanly(db, ["--from", src, *args], *fragments)


def test_from_must_be_a_finished_pretrain(source: tuple[Path, str]) -> None:
    db, src = source
    eval_run = RunStore.open(db).get(src)["summary"]["val_eval"]
    _fails_cleanly(
        db,
        ["--from", eval_run],
        f"--from {eval_run}: a finished eval run",
        "allowed: a finished pretrain run",
    )
    _fails_cleanly(db, ["--from", "r-00000000"], "no run 'r-00000000'", "transfer runs")
    steps = [c["step"] for c in RunStore.open(db).checkpoints(src)]
    _fails_cleanly(
        db,
        ["--from", f"{src}:999"],
        "no checkpoint at step 999",
        f"allowed: latest, {', '.join(map(str, steps))}",
    )


def _fake_pretrain(db: Path, config: dict, state: dict[str, torch.Tensor]) -> str:
    """A finished pretrain run whose only checkpoint holds `state` (config stored as given)."""
    store = RunStore.open(db)
    run = store.create_run("pretrain", config, seed=0)
    path = save_checkpoint(checkpoint_dir(db, run), 256, state, {}, config, {})
    store.add_checkpoint(run, 256, path, {})
    store.finish(run, {"steps": 256})
    return run


def test_checkpoint_of_another_architecture_fails_before_training(source: tuple[Path, str]) -> None:
    db, src = source
    store = RunStore.open(db)
    config, state = store.get(src)["config"], _final_state(store, src)
    # Goal embedder with a row missing: the checkpoint does not hold the 16 pretraining goals.
    fewer = {**state, "goal_embed.weight": state["goal_embed.weight"][:15].clone()}
    bad = _fake_pretrain(db, config, fewer)
    _fails_cleanly(
        db, ["--from", bad], f"--from {bad}", "not of this run's architecture (goal embedder rows differ)"
    )
    # The config says EmbCLIP (no codebook) but the weights are EmbCLIP-Codebook's.
    other = _fake_pretrain(db, {**config, "model": {**config["model"], "bottleneck": "none"}}, state)
    _fails_cleanly(db, ["--from", other], f"--from {other}: checkpoint is of another architecture")


def test_new_commands_have_help() -> None:
    for command in ("adapt", "sweep", "export", "plot"):
        result = runner.invoke(app, [command, "--help"])
        assert result.exit_code == 0 and len(result.output.strip()) > 50, command


def test_a_sources_imitation_warm_up_is_not_repeated_in_the_target() -> None:
    from transfer.config import load_config
    from transfer.jobs.adaptation import _target_config

    source = load_config("smoke", overrides=["ppo.imitation_steps=16000"])
    for preset in (None, "demo"):
        assert _target_config(source, "sapien-scenes", None, preset, []).ppo.imitation_steps == 0
    assert (
        _target_config(source, "sapien-scenes", None, None, ["ppo.imitation_steps=100"]).ppo.imitation_steps
        == 100
    )
    # Nor its goal-in-view loss: a pretraining lever, whose head stays with the source's trainer.
    assert (
        _target_config(
            load_config("smoke", overrides=["ppo.goal_aux_coef=0.5"]), "sapien-scenes", None, None, []
        ).ppo.goal_aux_coef
        == 0.0
    )
    # Nor its kickstarting, which now acts without a warm-up: asked for, it is the adaptation's own.
    kicked = load_config(
        "smoke", overrides=["ppo.imitation_steps=16000", "ppo.kickstart_coef=1.0", "ppo.teacher=explorer"]
    )
    assert _target_config(kicked, "sapien-scenes", None, "demo", []).ppo.kickstart_coef == 0.0
    asked = _target_config(kicked, "sapien-scenes", None, "demo", ["ppo.kickstart_coef=0.5"]).ppo
    assert (asked.kickstart_coef, asked.teacher, asked.imitation_steps) == (0.5, "explorer", 0)


def test_an_adaptation_trains_at_its_own_lr_whatever_lr_switches_its_source_had() -> None:
    """A source pretrained with PPO's own lr after its warm-up (ppo.rl_lr) or an lr schedule once
    made every adaptation train at that lr, so a sweep's lrs all gave the same trial."""
    from transfer.config import load_config
    from transfer.jobs.adaptation import _target_config
    from transfer.learn.ppo.trainer import phase_lr
    from transfer.report.collect import adaptation_switches

    source = load_config(
        "smoke", overrides=["ppo.imitation_steps=16000", "ppo.rl_lr=3e-4", "ppo.lr_schedule=[[0,2e-4]]"]
    )
    for lr in (1e-4, 4e-4):
        target = _target_config(source, "sapien-scenes", lr, "demo", []).ppo
        assert (target.rl_lr, target.lr_schedule) == (None, ())
        assert [phase_lr(target, imitation=False, start_step=s) for s in (0, 10**6)] == [lr, lr]
    # Asked for in adapt, an lr schedule is the adaptation's own, and its row names it.
    asked = _target_config(source, "sapien-scenes", 1e-4, "demo", ["ppo.lr_schedule=[[50000,5e-5]]"])
    assert phase_lr(asked.ppo, imitation=False, start_step=50000) == 5e-5
    # Named at the rollout start it acts at: the demo preset's rollouts (16 envs, 2,048 steps each from 20,480) start at 49,152, then 51,200.
    assert "lr_schedule=51200:5e-05" in adaptation_switches(asked.model_dump(mode="json"))


def test_the_plan_shows_the_reward_the_adapted_run_trains_with(source: tuple[Path, str]) -> None:
    """adapt inherits the source's domain.reward; the diff shows that one, and an override as a change."""
    db, src = source
    inherited = plan_adaptation(
        RunStore.open(db), AdaptRequest(src, "sapien-scenes", "policy,codebook", preset="smoke")
    )
    lines = {d.aspect: d for d in inherited.diff}
    assert (
        inherited.cfg.domain.reward.shaping == "l2_positive_only" and lines["reward.shaping"].status == "same"
    )
    changed_plan = plan_adaptation(
        RunStore.open(db),
        AdaptRequest(
            src,
            "sapien-scenes",
            "policy,codebook",
            preset="smoke",
            overrides=("domain.reward.shaping=positive_only", "domain.reward.failed_stop=-0.1"),
        ),
    )
    lines = {d.aspect: d for d in changed_plan.diff}
    assert changed_plan.cfg.domain.reward.shaping == "positive_only"
    assert (
        lines["reward.shaping"].source,
        lines["reward.shaping"].target,
        lines["reward.shaping"].status,
    ) == ("l2_positive_only", "positive_only", "changed")
    assert (lines["reward.failed_stop"].source, lines["reward.failed_stop"].target) == (0.0, -0.1)


def test_an_adaptation_stopped_before_its_first_checkpoint_is_not_resumed_from_untrained_weights(
    source: tuple[Path, str], tmp_path: Path
) -> None:
    db, src = source
    copy = copy_registry(db, tmp_path)
    run = _adapt(copy, src, "--set", "run.eval_episodes=0")
    with sqlite3.connect(copy) as con:  # as a kill before the first checkpoint leaves it
        con.execute("UPDATE runs SET status = 'crashed' WHERE id = ?", [run])
        con.execute("DELETE FROM checkpoints WHERE run = ?", [run])
    result = runner.invoke(app, ["resume", run, "--db", str(copy)])
    assert result.exit_code == 2, result.output
    assert "stopped before its first checkpoint" in result.stderr and result.stderr.count("\n") == 1
    assert RunStore.open(copy).get(run)["status"] == "crashed"  # left as it was
