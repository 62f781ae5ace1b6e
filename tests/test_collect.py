"""transfer.report.collect on a registry built by hand: rows, labels, curves, usage (no training)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
from sqlite_utils import Database

from transfer.config import load_config, rollout_start_at
from transfer.errors import UserError
from transfer.jobs.adaptation import _target_config
from transfer.jobs.training import resolve_config
from transfer.report import collect
from transfer.requests import stored_groups
from transfer.runs.store import RunStore, migrations

ROOT = Path(__file__).resolve().parents[1]


def _pretrain(store: RunStore, bottleneck: str = "codebook", seed: int = 0, **sets: str) -> str:
    cfg = load_config(
        "smoke", overrides=[f"model.bottleneck={bottleneck}", *(f"{k}={v}" for k, v in sets.items())]
    ).model_dump(mode="json")
    run = store.create_run("pretrain", cfg, seed)
    store.log_metrics(run, 100, {"train/success_rate": 0.25})
    store.log_metrics(run, 200, {"train/success_rate": float("nan")})  # dropped: not finite
    store.log_metrics(run, 300, {"train/success_rate": 0.5})
    store.finish(run, {"steps": 300})
    return run


def _eval(
    store: RunStore,
    parent: str,
    domain: str,
    split: str,
    seed: int,
    successes: list[int],
    usage: list[float] | None = None,
) -> str:
    run = store.create_run(
        "eval",
        {
            "run": parent,
            "checkpoint": 300,
            "domain": domain,
            "split": split,
            "episodes": len(successes),
            "seed": seed,
        },
        seed,
        parent=parent,
    )
    store.add_episodes(
        run,
        [
            {
                "episode": i,
                "seed": i,
                "house": 1,
                "goal": "Bed",
                "success": s,
                "length": 10,
                "path_length": 2.0,
                "shortest_path": 1.0,
                "shortest_length": 5,
                "invalid": 1,
                "curvature": 0.1,
                "spl": 0.5 * s,
                "sel": 0.5 * s,
                "positions": [[0, 0]],
                "actions": [0],
            }
            for i, s in enumerate(successes)
        ],
    )
    summary: dict = {"manifest": f"m-{domain}-{split}-{len(successes)}"}
    if usage is not None:
        summary["codebook/usage"] = usage
    store.finish(run, summary)
    return run


def test_eval_runs_group_into_rows_by_what_was_trained_and_pool_seeds() -> None:
    store = RunStore.open(":memory:")
    base, code = _pretrain(store, "none"), _pretrain(store, "codebook")
    evals = [
        _eval(store, base, "pybullet-houses", "test", 0, [1, 0]),
        _eval(store, base, "pybullet-houses", "test", 1, [1, 1]),
        _eval(store, code, "sapien-scenes", "test", 0, [0, 0]),
    ]
    rows = collect.table_rows(store, [], evals)
    assert [(r.benchmark, r.finetuned, r.model, sorted(r.scores)) for r in rows] == [
        ("pybullet-houses", "Pretrained", "EmbCLIP", [0, 1]),
        ("sapien-scenes", "Zero-shot", "EmbCLIP-Codebook", [0]),
    ]
    assert [e.success for e in rows[0].scores[1]] == [True, True]


def test_rows_of_one_benchmark_on_different_manifests_are_refused() -> None:
    store = RunStore.open(":memory:")
    run = _pretrain(store)
    evals = [
        _eval(store, run, "pybullet-houses", "test", 0, [1, 0]),
        _eval(store, run, "pybullet-houses", "test", 1, [1, 0, 1]),
    ]
    with pytest.raises(UserError, match="different episode manifests"):
        collect.table_rows(store, [], evals)


def test_the_bench_preset_pretrains_with_the_learned_recipe_unless_paper_and_labels_every_switch() -> None:
    """`transfer pretrain --preset bench` trains with transfer/recipes/bench.toml (docs/notebook/,
    sections 13, 17 and 20); `--paper` and the other presets keep the paper's recipe. Its agents are
    never labelled as the paper's, nor as ones on the default sem_cnn file."""
    by_hand = [
        "model.backbone=sem_cnn",
        "model.backbone_weights=transfer/weights/sem_cnn_60k.safetensors",
        "ppo.teacher=explorer",
    ]
    by_hand += [
        "ppo.imitation_steps=150000",
        "ppo.kickstart_coef=1.0",
        "ppo.goal_aux_coef=1.0",
        "ppo.minibatches=4",
        "ppo.lr=1e-3",
    ]
    by_hand += ["ppo.rl_lr=3e-4", "ppo.lr_schedule=[[1000000,1e-4]]", "ppo.value_clip=false"]
    recipe = resolve_config("pybullet-houses", "codebook", "bench", None, [])
    assert recipe == load_config("bench", overrides=[*by_hand, "model.bottleneck=codebook"])
    assert resolve_config("pybullet-houses", "codebook", "bench", None, [], paper=True) == load_config(
        "bench", overrides=["model.bottleneck=codebook"]
    )
    # none of its own
    assert resolve_config("pybullet-houses", "baseline", "demo", None, []) == load_config(
        "demo", overrides=["model.bottleneck=none"]
    )
    # The file is a plain config too: another preset trains with it through --config.
    assert load_config("demo", ROOT / "transfer" / "recipes" / "bench.toml") == load_config(
        "demo", overrides=by_hand
    )
    # An override still wins over the recipe, and the adaptation side never reads it.
    assert (
        resolve_config(
            "pybullet-houses", "codebook", "bench", None, ["ppo.imitation_steps=0"]
        ).ppo.imitation_steps
        == 0
    )
    adapted = _target_config(load_config("smoke"), "sapien-scenes", 1e-4, "bench", []).ppo
    assert (adapted.minibatches, adapted.teacher, adapted.lr, adapted.total_steps, adapted.value_clip) == (
        1,
        "expert",
        1e-4,
        2_000_000,
        True,
    )
    label = collect.agent_label(recipe.model_dump(mode="json"))
    assert label == (
        # The pair at 1M is written where it acts: the first rollout to start at or after it.
        "EmbCLIP-Codebook [sem_cnn: sem_cnn_60k] + DAgger {lr=0.001, rl_lr=0.0003, lr_schedule=1001472:0.0001, kickstart=1, minibatches=4, "
        "teacher=explorer, goal_aux=1.0, value_clip=False}"
    )


def test_only_finished_eval_runs_make_rows() -> None:
    store = RunStore.open(":memory:")
    run = _pretrain(store)
    with pytest.raises(UserError, match="allowed: finished eval runs"):
        collect.table_rows(store, [], [run])
    with pytest.raises(UserError, match="nothing to export"):
        collect.table_rows(store, [], [])


def test_labels_name_the_paper_model_and_every_switch_that_is_not_the_papers() -> None:
    paper = load_config("smoke").model_dump(mode="json")
    assert collect.agent_label(paper) == "EmbCLIP-Codebook"
    odd = load_config(
        "smoke",
        overrides=[
            "model.backbone=sem_cnn",
            "domain.reward.success=5",
            "ppo.minibatches=4",
            "domain.failed_done_ends=false",
        ],
    )
    assert (
        collect.agent_label(odd.model_dump(mode="json"))
        == "EmbCLIP-Codebook [sem_cnn] {success=5.0, failed_done_ends=False, minibatches=4}"
    )
    warm = load_config("smoke", overrides=["model.codebook_temperature=0.03"]).model_dump(mode="json")
    assert collect.agent_label(warm) == "EmbCLIP-Codebook {codebook_temperature=0.03}"
    # Another weights file of one backbone is named; the default file, named by hand, is not.
    for weights, tag in (
        ("transfer/weights/sem_cnn_60k.safetensors", "[sem_cnn: sem_cnn_60k]"),
        ("transfer/weights/sem_cnn.safetensors", "[sem_cnn]"),
    ):
        other = load_config(
            "smoke", overrides=["model.backbone=sem_cnn", f"model.backbone_weights={weights}"]
        ).model_dump(mode="json")
        assert collect.agent_label(other) == f"EmbCLIP-Codebook {tag}"
    mine = load_config(
        "smoke", overrides=["model.backbone=sem_cnn", "model.backbone_weights=/data/mine.safetensors"]
    ).model_dump(mode="json")
    # not pooled with a packaged file of that stem
    assert collect.agent_label(mine) == "EmbCLIP-Codebook [sem_cnn: /data/mine.safetensors]"
    ext = load_config(
        "smoke", overrides=["model.backbone=resnet18", "model.backbone_weights=/data/resnet18.pth"]
    ).model_dump(mode="json")
    # always named by a file: labelled by the backbone, as before
    assert collect.agent_label(ext) == "EmbCLIP-Codebook [resnet18]"
    assert collect.finetuned_label(["adaptation"]) == "Adaptation Module"  # stored before the scorer's group
    assert (
        collect.finetuned_label(["adaptation", "scorer"], ["backbone", "codebook", "policy"])
        == "Adaptation Module"
    )
    assert (
        collect.finetuned_label(["adaptation"], ["backbone", "scorer", "codebook", "policy"])
        == "Adaptation Module (scorer frozen)"
    )
    assert stored_groups(["backbone", "codebook", "policy"], ["adaptation"]) == (
        ("backbone", "codebook", "policy"),
        ("adaptation", "scorer"),
    )
    assert stored_groups(["backbone", "adaptation"], ["codebook", "policy"])[0] == (
        "backbone",
        "adaptation",
        "scorer",
    )
    assert collect.finetuned_label(["adaptation", "codebook", "policy"]) == "Entire Model"
    assert (
        collect.finetuned_label(["adaptation", "codebook", "policy", "backbone"]) == "Entire Model + backbone"
    )


def test_curves_drop_non_finite_points_and_keep_two_runs_of_one_seed_apart() -> None:
    store = RunStore.open(":memory:")
    a, b = _pretrain(store, seed=3), _pretrain(store, seed=3)
    out = collect.curves(store, {"m": [a, b]})
    assert out == {"m": {3: [(100, 0.25), (300, 0.5)], 4: [(100, 0.25), (300, 0.5)]}}


def test_usage_and_the_pretrain_behind_an_eval_run() -> None:
    store = RunStore.open(":memory:")
    run = _pretrain(store)
    ev = _eval(store, run, "pybullet-houses", "val", 0, [1], usage=[0.25, 0.75])
    np.testing.assert_array_equal(collect.usage(store, ev), [0.25, 0.75])
    assert collect.usage(store, None) is None
    assert collect.pretrain_id(store, ev) == run


def test_a_lineage_reads_as_the_one_run_with_its_lr_schedule() -> None:
    """Each branch's PPO lr becomes a schedule pair at the step it began; a stage's own schedule
    counts only while that stage trained; an lr that does not change adds nothing."""

    def cfg(**ppo: object) -> dict:
        return {"model": {"bottleneck": "codebook"}, "ppo": {"lr": 1e-3, "imitation_steps": 150_000, **ppo}}

    warm = cfg(rl_lr=3e-4)
    merged = collect.lineage_config([(warm, 0), (cfg(rl_lr=1e-4), 1_001_472)])
    assert (
        merged["ppo"]["rl_lr"] == 3e-4
        and merged["ppo"]["lr"] == 1e-3
        and merged["ppo"]["lr_schedule"] == [[1_001_472, 1e-4]]
    )
    one_run = cfg(rl_lr=3e-4, lr_schedule=[[1_001_472, 1e-4]])
    assert collect.agent_label(merged) == collect.agent_label(one_run)
    # one run: as it is
    assert collect.lineage_config([(one_run, 0)])["ppo"]["lr_schedule"] == [[1_001_472, 1e-4]]

    # Without a warm-up PPO trains at ppo.lr from the start; the first stage's pair at 2000 never
    # applied: the branch at 1000 had begun.
    def plain(lr: float, **ppo: object) -> dict:
        return {"model": {"bottleneck": "none"}, "ppo": {"lr": lr, **ppo}}

    cut = collect.lineage_config(
        [(plain(3e-4, lr_schedule=[[500, 2e-4], [2000, 5e-5]]), 0), (plain(1e-4), 1000)]
    )
    assert (
        cut["ppo"]["lr"] == 3e-4
        and cut["ppo"]["rl_lr"] is None
        and cut["ppo"]["lr_schedule"] == [[500, 2e-4], [1000, 1e-4]]
    )
    later = collect.lineage_config([(plain(3e-4), 0), (plain(1e-4, lr_schedule=[[900, 5e-5]]), 600)])
    assert later["ppo"]["lr"] == 3e-4 and later["ppo"]["lr_schedule"] == [[600, 1e-4], [900, 5e-5]]
    same = collect.lineage_config([(warm, 0), (cfg(rl_lr=3e-4), 700_000)])
    assert same["ppo"]["lr_schedule"] == [] and collect.agent_label(same) == collect.agent_label(warm)
    # Within the warm-up, pairs and branches only set where PPO starts: the run that starts there.
    inside = collect.lineage_config(
        [(cfg(rl_lr=3e-4, lr_schedule=[[500, 2e-4]]), 0), (cfg(rl_lr=1e-4), 1000)]
    )
    assert inside["ppo"]["rl_lr"] == 1e-4 and inside["ppo"]["lr_schedule"] == []
    assert collect.agent_label(inside) == collect.agent_label(cfg(rl_lr=1e-4))
    # A first stage with no rl_lr trained PPO at its lr: a later branch's rl_lr is a schedule pair,
    # not a made-up rl_lr (the shipped 450k agents' lineages are of this kind).
    no_rl = collect.lineage_config([(cfg(), 0), (cfg(rl_lr=1e-4), 301_056)])
    assert no_rl["ppo"]["rl_lr"] is None and no_rl["ppo"]["lr_schedule"] == [[301_056, 1e-4]]
    assert collect.agent_label(collect.lineage_config([(cfg(), 0), (cfg(), 301_056)])) == collect.agent_label(
        cfg()
    )
    # The warm-up is the first stage's, even where a later stage's config says none.
    kept = collect.lineage_config(
        [
            (warm, 0),
            ({**cfg(rl_lr=1e-4), "ppo": {"lr": 1e-3, "imitation_steps": 0, "rl_lr": 1e-4}}, 1_001_472),
        ]
    )
    assert (
        kept["ppo"]["imitation_steps"] == 150_000
        and " + DAgger" in collect.agent_label(kept)
        and kept["ppo"]["lr_schedule"] == [[1_001_472, 1e-4]]
    )


def test_a_schedule_pair_reads_as_the_rollout_start_it_acts_at() -> None:
    """The trainer gives a rollout the lr of its start (phase_lr); 16 envs with rollouts of 32, 64,
    then 128 steps start at 0, 512, ..., 100352, 101376, ..., 200704, 202752, ..., 1001472."""
    stages = [[32, 100_000], [64, 100_000], [128, 0]]
    assert [
        rollout_start_at(stages, 16, s) for s in (0, 1, 512, 100_000, 100_352, 200_000, 1_000_000, 1_001_472)
    ] == [
        0,
        512,
        512,
        100_352,
        100_352,
        200_704,
        1_001_472,
        1_001_472,
    ]
    ppo = {
        "num_envs": 16,
        "rollout_stages": stages,
        "lr_schedule": [[1_000_000, 1e-4], [1_001_000, 5e-5], [1_500_000, 2e-5]],
    }
    # two pairs before one start: the later acts
    assert collect.effective_schedule(ppo) == [
        (1_001_472, 5e-5),
        (1_501_184, 2e-5),
    ]


def test_a_schedule_pair_and_a_branch_at_the_next_checkpoint_share_a_label() -> None:
    """The shipped 2M pair: EmbCLIP lowered PPO's lr by a schedule pair at 1M, EmbCLIP-Codebook by a
    branch at the checkpoint of 1,001,472. The same updates got the same lr, so the labels differ
    in the model's name alone (what export's paired difference needs)."""
    store = RunStore.open(":memory:")
    sets = [
        "ppo.imitation_steps=1000",
        "ppo.lr=1e-3",
        "ppo.rl_lr=3e-4",
        "ppo.num_envs=16",
        "ppo.rollout_stages=[[32,100000],[64,100000],[128,0]]",
    ]
    scheduled = load_config(
        "smoke", overrides=[*sets, "model.bottleneck=none", "ppo.lr_schedule=[[1000000,1e-4]]"]
    ).model_dump(mode="json")
    first = load_config("smoke", overrides=sets).model_dump(mode="json")
    branch = load_config("smoke", overrides=[*sets, "ppo.rl_lr=1e-4"]).model_dump(mode="json")
    a = store.create_run("pretrain", scheduled, 0)
    root = store.create_run("pretrain", first, 0)
    b = store.create_run("pretrain", branch, 0, parent=root, parent_step=1_001_472)
    names = collect.pretrain_label(store, a), collect.pretrain_label(store, b)
    assert names[0].startswith("EmbCLIP + DAgger") and names[1].startswith("EmbCLIP-Codebook + DAgger")
    assert names[0].removeprefix("EmbCLIP") == names[1].removeprefix("EmbCLIP-Codebook")
    assert "lr_schedule=1001472:0.0001" in names[0]


def test_an_unbranched_shipped_agent_is_labelled_from_its_config_not_an_older_provenance() -> None:
    """A registry (or a sweep pack) that imported pretrained:baseline-2m before the rule above holds
    its old label in the row's summary; the label is made from the config again."""
    store = RunStore.open(":memory:")
    cfg = load_config(
        "smoke", overrides=["model.bottleneck=none", "ppo.num_envs=16", "ppo.lr_schedule=[[1000,1e-4]]"]
    ).model_dump(mode="json")
    old = {"model": "EmbCLIP {lr_schedule=1000:0.0001}", "branched_from": []}
    run = store.create_run("pretrain", cfg, 0)
    store.finish(run, {"shipped": old})
    assert collect.pretrain_label(store, run) == "EmbCLIP {lr_schedule=1024:0.0001}"
    branched = store.create_run("pretrain", cfg, 0)
    store.finish(branched, {"shipped": {**old, "branched_from": [{"run": "r-x"}]}})
    # its earlier stages are not here: as shipped
    assert collect.pretrain_label(store, branched) == old["model"]


def test_the_value_loss_is_clipped_as_the_papers_and_runs_stored_before_the_switch_read_unclipped(
    tmp_path: Path,
) -> None:
    """ppo.value_clip defaults to the paper's clipped value loss; a registry made before the switch
    existed (every run then trained with the plain error) says so once opened, labels name it, and an
    adaptation trains with the clipped loss whatever its source did, unless asked otherwise."""
    paper = load_config("smoke").model_dump(mode="json")
    assert paper["ppo"]["value_clip"] is True and collect.agent_label(paper) == "EmbCLIP-Codebook"
    db = tmp_path / "runs.db"
    raw = Database(sqlite3.connect(db))
    migrations.apply(raw, stop_before="name_the_plain_value_loss")  # a registry made before the switch
    store = RunStore(raw, "runs.db", db)
    old = {**paper, "ppo": {k: v for k, v in paper["ppo"].items() if k != "value_clip"}}
    legacy, new = store.create_run("pretrain", old, 0), store.create_run("pretrain", paper, 0)
    evaluation = store.create_run("eval", {"run": legacy, "checkpoint": 0}, 0)
    for run in (legacy, new, evaluation):
        store.finish(run, {})
    raw.close()
    store = RunStore.open(db)
    assert store.get(legacy)["config"]["ppo"]["value_clip"] is False
    assert store.get(new)["config"] == paper and store.get(evaluation)["config"] == {
        "run": legacy,
        "checkpoint": 0,
    }
    assert collect.pretrain_label(store, legacy) == "EmbCLIP-Codebook {value_clip=False}"
    assert collect.pretrain_label(store, new) == "EmbCLIP-Codebook"
    # A branched shipped agent keeps the label it shipped with, plus the switch named since.
    shipped = store.create_run("pretrain", store.get(legacy)["config"], 0)
    store.finish(
        shipped, {"shipped": {"model": "EmbCLIP-Codebook {lr=0.001}", "branched_from": [{"run": "r-x"}]}}
    )
    assert collect.pretrain_label(store, shipped) == "EmbCLIP-Codebook {lr=0.001, value_clip=False}"
    bare = collect.named_since(collect.AgentKey("EmbCLIP"), store.get(legacy)["config"])
    assert bare.label == "EmbCLIP {value_clip=False}"
    # The adaptation's value loss is the paper's whatever its source's was; asked otherwise, its row says so.
    from transfer.config import Config

    source = Config.model_validate(store.get(legacy)["config"])
    assert _target_config(source, "sapien-scenes", 1e-4, None, []).ppo.value_clip is True
    plain = _target_config(source, "sapien-scenes", 1e-4, None, ["ppo.value_clip=false"]).model_dump(
        mode="json"
    )
    assert collect.adaptation_switches(plain) == ["value_clip=False"]


def test_a_zero_shot_row_two_sweeps_share_is_written_once_and_rows_follow_the_papers_order() -> None:
    from transfer.report.table import AgentKey, EpisodeScore, TableRow

    def row(part: str, model: str, success: bool) -> TableRow:
        return TableRow(
            "sapien-scenes",
            part,
            AgentKey.parse(model),
            None,
            {
                0: [
                    EpisodeScore(
                        0, success, 10, 0.5 if success else 0.0, 0.5 if success else 0.0, 0.0, 1.0, "Bed"
                    )
                ]
            },
        )

    given = [
        row("Zero-shot", "EmbCLIP", False),
        row("Adaptation Module", "EmbCLIP", True),
        row("Zero-shot", "EmbCLIP-Codebook", True),
        row("Adaptation Module", "EmbCLIP-Codebook", True),
        row("Zero-shot", "EmbCLIP", False),  # sweep 3 brings sweep 1's zero-shot evaluations again
        row("Entire Model", "EmbCLIP", True),
        row("Zero-shot", "EmbCLIP-Codebook", True),
        row("Entire Model", "EmbCLIP-Codebook", False),
        row("Zero-shot", "EmbCLIP", True),  # another agent under the same name (scored otherwise): kept
    ]
    rows = collect.paper_order(collect.unique(given))
    assert [(r.finetuned, r.model) for r in rows] == [
        ("Zero-shot", "EmbCLIP"),
        ("Zero-shot", "EmbCLIP-Codebook"),
        ("Zero-shot", "EmbCLIP"),
        ("Adaptation Module", "EmbCLIP"),
        ("Adaptation Module", "EmbCLIP-Codebook"),
        ("Entire Model", "EmbCLIP"),
        ("Entire Model", "EmbCLIP-Codebook"),
    ]
