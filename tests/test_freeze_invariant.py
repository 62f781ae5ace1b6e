"""The freeze plan's invariant, over every plan and every backbone kind with weights: after a few
real PPO updates, every tensor of a group named trainable moved, every tensor of a frozen group is
bit-identical, and the stored config lists exactly the groups that moved. A backbone kind that
cannot be trained is refused with one line, never accepted and ignored.

The kinds and plans are derived from their sources (`BackboneName`, `GROUPS`), so a new backbone
or group is covered here without a new test. Each case adapts within pybullet-houses at 64 px with
the sampler in this process and one PPO update: under a second a case here. Kinds whose model code is an optional extra
(`transfer.learn.backbones.OPTIONAL_EXTRAS`) are not installed by the default set-up, so they are not
built here; the test checks that every other kind is.
"""

from __future__ import annotations

import typing
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from cli import app
from transfer.config import BackboneName, load_config
from transfer.errors import UserError
from transfer.jobs.adaptation import adapt, plan_adaptation
from transfer.learn.backbones import NEVER_TRAINED, OPTIONAL_EXTRAS, ResNet18
from transfer.learn.policy import GROUPS, build_policy
from transfer.requests import AdaptRequest
from transfer.runs.checkpoints import load_checkpoint, save_checkpoint
from transfer.runs.folders import checkpoint_dir
from transfer.runs.store import RunStore

# the oracle has no weights
KINDS = [k for k in typing.get_args(BackboneName) if k not in OPTIONAL_EXTRAS and k != "semantic_oracle"]
# Every plan a user can write: none, each single group, the paper's adaptation module (the default), and
# each of them with the backbone unfrozen where that does not clash.
FREEZES = ["none", *GROUPS, "policy,codebook"]
PLANS = [(f, []) for f in FREEZES] + [(f, ["backbone"]) for f in FREEZES if "backbone" not in f.split(",")]
# every plan on every kind: about 70 cases, under a second each
CASES = [(k, f, u) for k in KINDS for f, u in PLANS]
FAST = [
    "ppo.workers=0",
    "ppo.num_envs=2",
    "ppo.rollout_stages=[[8, 0]]",
    "ppo.total_steps=16",
    "ppo.epochs=1",
    "run.eval_episodes=0",
]


def _weights(kind: str, folder: Path) -> str | None:
    """A weights file the test makes for a kind that needs one named (no download)."""
    if kind != "resnet18":
        return None
    path = folder / "resnet18.safetensors"
    if not path.exists():
        torch.manual_seed(0)
        save_file({k: v.contiguous() for k, v in ResNet18().state_dict().items()}, str(path))
    return str(path)


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory, one_thread) -> tuple[Path, dict[str, str]]:
    """A finished pretrain run (codebook model, 64 px, its initial weights) per backbone kind: (db, {kind: run})."""
    folder = tmp_path_factory.mktemp("freeze")
    db = folder / "runs.db"
    store = RunStore.open(db)
    runs = {}
    for kind in KINDS:
        sets = ["domain.resolution=64", f"model.backbone={kind}"]
        weights = _weights(kind, folder)
        if weights:
            sets.append(f"model.backbone_weights={weights}")
        cfg = load_config("smoke", None, sets)
        config = cfg.model_dump(mode="json")
        run = store.create_run("pretrain", config, seed=0)
        path = save_checkpoint(checkpoint_dir(db, run), 256, build_policy(cfg).state_dict(), {}, config, {})
        store.add_checkpoint(run, 256, path, {})
        store.finish(run, {"steps": 256})
        runs[kind] = run
    return db, runs


def test_every_kind_with_weights_in_the_default_set_up_is_covered() -> None:
    assert set(KINDS) | set(OPTIONAL_EXTRAS) | {"semantic_oracle"} == set(typing.get_args(BackboneName))
    assert {"sem_cnn", "random_cnn", "trained_cnn", "efficientnet_lite0"} <= set(KINDS)


def _moved_groups(db: Path, source: str, run: str, groups: dict[str, list[str]]) -> tuple[set[str], set[str]]:
    """(groups all of whose tensors moved, groups any of whose tensors moved), over non-empty groups."""
    store = RunStore.open(db)
    before = load_checkpoint(store.checkpoints(source)[-1]["path"]).model_state
    after = load_checkpoint(store.checkpoints(run)[-1]["path"]).model_state
    # goal_embed is pruned by name across domains; within one domain it keeps its rows and compares as it is.
    moved = {g: [not torch.equal(before[n], after[n]) for n in names] for g, names in groups.items() if names}
    return {g for g, m in moved.items() if all(m)}, {g for g, m in moved.items() if any(m)}


@pytest.mark.parametrize(
    ("kind", "freeze", "unfreeze"), CASES, ids=[f"{k}-{f}{'+unfreeze' if u else ''}" for k, f, u in CASES]
)
def test_what_trains_is_what_the_plan_says(
    sources: tuple[Path, dict[str, str]], kind: str, freeze: str, unfreeze: list[str]
) -> None:
    db, runs = sources
    src = runs[kind]
    if unfreeze and kind in NEVER_TRAINED:
        with pytest.raises(UserError, match=f"--unfreeze backbone: backbone {kind} cannot be finetuned"):
            plan_adaptation(
                RunStore.open(db),
                AdaptRequest(
                    src, "pybullet-houses", freeze, tuple(unfreeze), preset="smoke", overrides=tuple(FAST)
                ),
            )
        return
    plan = plan_adaptation(
        RunStore.open(db),
        AdaptRequest(src, "pybullet-houses", freeze, tuple(unfreeze), preset="smoke", overrides=tuple(FAST)),
    )
    run = adapt(plan, RunStore.open(db))
    stored = RunStore.open(db).get(run)["config"]["adapt"]
    assert stored["trainable"] == list(plan.freeze.trainable)
    from transfer.jobs.evaluation import load_run_policy

    groups = load_run_policy(RunStore.open(db), run)[0].parameter_groups()
    all_moved, any_moved = _moved_groups(db, src, run, groups)
    named = {g for g in stored["trainable"] if groups[g]}
    assert all_moved == named, f"trainable {sorted(named)}, every tensor moved in {sorted(all_moved)}"
    assert any_moved == named, f"frozen groups with a moved tensor: {sorted(any_moved - named)}"


def test_unfreeze_backbone_is_refused_in_one_line_for_the_general_encoder(
    sources: tuple[Path, dict[str, str]],
) -> None:
    db, runs = sources
    before = len(RunStore.open(db).list_runs())
    args = [
        "adapt",
        "--from",
        runs["efficientnet_lite0"],
        "--domain",
        "pybullet-houses",
        "--freeze",
        "none",
        "--unfreeze",
        "backbone",
        "--preset",
        "smoke",
    ]
    result = CliRunner().invoke(app, [*args, "--db", str(db)])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert (
        len(lines) == 1
        and "efficientnet_lite0 cannot be finetuned" in lines[0]
        and "allowed: drop --unfreeze backbone" in lines[0]
    )
    assert len(RunStore.open(db).list_runs()) == before
