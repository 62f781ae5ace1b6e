"""`transfer adapt`: carry a pretrained agent into a new domain and finetune only some of it.

    source run's checkpoint -> goal rows pruned by name -> freeze plan by group -> PPO in the
    target domain -> check every frozen tensor is bit-identical -> an `adapt` run (parent: source)

Everything that can be wrong (run, checkpoint, groups, goals, actions, camera) fails before the
run row exists. The freeze plan is the one owner of "frozen": it sets requires_grad, and from that
alone the optimiser takes its parameters, a frozen backbone stays in eval mode, runs without a
graph and has its features cached (transfer.learn.backbones.Backbone.trainable). A backbone that
cannot train (transfer.learn.backbones.NEVER_TRAINED) is refused, never accepted and ignored. Dropout on the code probabilities stays active while training, because it acts on
the (trainable) scorer's output, not on frozen weights.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from pydantic import ValidationError

from adapters.diff import DiffLine, domain_diff, errors
from adapters.errors import AdaptError
from adapters.freeze import FreezePlan, apply_freeze, freeze_guard, parse_freeze
from adapters.goals import goal_pruning, prune_rows
from domains.registry import DomainError, domain_spec
from domains.task import ACTIONS
from transfer.config import (
    PRESETS,
    AdaptConfig,
    Config,
    PPOConfig,
    RewardConfig,
    adapt_schedule,
    load_config,
    merge_trees,
)
from transfer.errors import UserError
from transfer.jobs.training import OnUpdate, train_run
from transfer.learn.backbones import can_train
from transfer.learn.policy import GROUPS, EmbCLIPPolicy
from transfer.requests import AdaptRequest
from transfer.runs.checkpoints import load_checkpoint
from transfer.runs.refs import refuse_oracle, source_checkpoint
from transfer.runs.store import RunStore


@dataclass(frozen=True)
class AdaptPlan:
    """What `adapt` will do, decided before any training: shown to the user, stored with the run."""

    source: str
    checkpoint: int
    cfg: Config
    freeze: FreezePlan
    diff: list[DiffLine]
    state: dict[str, torch.Tensor]  # the source weights, goal rows already pruned


def describe_domain(name: str, resolution: int, reward: RewardConfig) -> dict:
    """A domain as the plain description adapters.diff compares; `reward` is the one a run trains
    with (its config's `domain.reward`), not the domain's built-in default."""
    spec = domain_spec(name, resolution)
    return {
        "goals": list(spec.goal_categories),
        "actions": list(ACTIONS),
        "camera": {
            "resolution": spec.camera.resolution,
            "vfov_deg": spec.camera.vfov_deg,
            "height": spec.camera.height,
        },
        "motion": {
            "step": spec.motion.step,
            "turn_deg": spec.motion.turn_deg,
            "look_deg": spec.motion.look_deg,
        },
        "reward": reward.model_dump(mode="json"),
        "max_steps": spec.max_steps,
    }


def _target_config(
    source_cfg: Config, domain: str, lr: float | None, preset: str | None, overrides: list[str]
) -> Config:
    """The source's model and resolution; the preset's PPO and run settings with its adaptation
    schedule (transfer.config.presets.ADAPT_SCHEDULES; the paper's by default); then overrides."""
    tree = source_cfg.model_dump(mode="json")
    tree["domain"] = {**tree["domain"], "name": domain, "split": "train", "curriculum": []}
    # The paper adapts by RL alone: a source's imitation warm-up (and the critic warm-up after it)
    # and its kickstarting are not repeated in the target (its teacher would label the target
    # domain); `--set ppo.imitation_steps=N` or `--set ppo.kickstart_coef=W` asks for them, and the
    # table names them. Nor is the goal-in-view loss: a pretraining lever, whose head stayed with
    # the source's trainer (`--set ppo.goal_aux_coef=W` trains a new one). Nor are its lr after the
    # warm-up and its lr schedule: the adaptation's lr is ppo.lr, the row's LR column, and a source's
    # rl_lr would otherwise overrule every lr a sweep asks for. Its value loss is the paper's clipped
    # one whatever its source trained with (`--set ppo.value_clip=false` asks for the plain error).
    tree["ppo"] = {
        **tree["ppo"],
        "value_clip": True,
        "imitation_steps": 0,
        "critic_warmup_steps": 0,
        "goal_aux_coef": 0.0,
        "kickstart_coef": 0.0,
        "rl_lr": None,
        "lr_schedule": [],
    }
    if preset is not None:
        if preset not in PRESETS:
            raise UserError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
        tree = merge_trees(tree, {k: v for k, v in PRESETS[preset].items() if k in ("ppo", "run")})
    # The adaptation's own PPO schedule, not the source's pretraining stages (nor the preset's
    # pretraining stages): the paper's unless the preset names another; `--set` still overrides it.
    tree["ppo"] = {**tree["ppo"], **adapt_schedule(preset)}
    cfg = load_config(None, None, overrides, base=tree)
    if cfg.model != source_cfg.model or cfg.domain.resolution != source_cfg.domain.resolution:
        raise UserError(
            "model.* and domain.resolution come from the pretrained run and cannot be overridden in adapt"
        )
    if lr is not None:  # the lr travels as a float to the optimiser's config, validated by its field's bounds
        try:
            cfg = cfg.model_copy(update={"ppo": PPOConfig.model_validate({**cfg.ppo.model_dump(), "lr": lr})})
        except ValidationError:
            raise UserError(f"--lr {lr}: allowed: 0 < lr < 1") from None
    return cfg


def plan_adaptation(store: RunStore, request: AdaptRequest) -> AdaptPlan:
    """Every check of `adapt`, and the pruned weights; raises UserError before anything is written."""
    source, domain, seed = request.source, request.domain, request.seed
    row, ck_row = source_checkpoint(store, source)
    refuse_oracle(row, request.allow_oracle)
    source_cfg = Config.model_validate(row["config"])
    try:
        target = domain_spec(domain)
        fplan = parse_freeze(request.freeze, GROUPS, request.unfreeze)
        why = can_train(source_cfg.model.backbone)
        if "backbone" in fplan.trainable and why is not None:
            raise AdaptError(
                f"--unfreeze backbone: backbone {source_cfg.model.backbone} cannot be finetuned, {why}; allowed: drop --unfreeze backbone"
            )
        # inherits the source's domain.reward unless overridden
        cfg = _target_config(source_cfg, domain, request.lr, request.preset, list(request.overrides))
        diff = domain_diff(
            describe_domain(source_cfg.domain.name, source_cfg.domain.resolution, source_cfg.domain.reward),
            describe_domain(domain, source_cfg.domain.resolution, cfg.domain.reward),
        )
        bad = errors(diff)
        if bad:
            raise AdaptError(
                f"cannot adapt across {', '.join(f'{d.aspect} ({d.source} -> {d.target})' for d in bad)}"
            )
        source_goals = domain_spec(source_cfg.domain.name).goal_categories
        pruning = goal_pruning(source_goals, target.goal_categories)
    except (AdaptError, DomainError) as e:
        raise UserError(str(e)) from None
    if seed is not None:
        cfg = cfg.model_copy(update={"run": cfg.run.model_copy(update={"seed": seed})})
    ck = load_checkpoint(ck_row["path"])
    state = dict(ck.model_state)
    if "goal_embed.weight" not in state or state["goal_embed.weight"].shape[0] != len(source_goals):
        raise UserError(
            f"--from {source}: checkpoint {ck_row['path']} is not of this run's architecture (goal embedder rows differ)"
        )
    state["goal_embed.weight"] = prune_rows(state["goal_embed.weight"], pruning)
    adapt = AdaptConfig(
        source=row["id"],
        checkpoint=ck.step,
        frozen=fplan.frozen,
        trainable=fplan.trainable,
        goals_dropped=pruning.dropped,
    )
    return AdaptPlan(row["id"], ck.step, cfg.model_copy(update={"adapt": adapt}), fplan, diff, state)


def build_adapted(plan: AdaptPlan) -> tuple[EmbCLIPPolicy, dict[str, dict[str, int]]]:
    """The target-domain policy with the source's weights, frozen by plan; parameter counts per group."""
    torch.manual_seed(plan.cfg.run.seed)
    policy = EmbCLIPPolicy(
        plan.cfg.model,
        domain_spec(plan.cfg.domain.name).goal_categories,
        image_size=plan.cfg.domain.resolution,
    )
    try:
        policy.load_state_dict(plan.state, strict=True)
    except RuntimeError as e:
        raise UserError(
            f"--from {plan.source}: checkpoint is of another architecture ({str(e).splitlines()[1].strip() if len(str(e).splitlines()) > 1 else e})"
        ) from None
    return policy, apply_freeze(policy, policy.parameter_groups(), plan.freeze)


def adapt(
    plan: AdaptPlan,
    store: RunStore,
    on_update: OnUpdate | None = None,
    on_start: Callable[[str], None] | None = None,
) -> str:
    """Run the plan: PPO in the target domain; fails the run if a frozen tensor moved."""
    policy, _ = build_adapted(plan)
    # the same plan again (idempotent), and the snapshot of what it froze
    check = freeze_guard(policy, policy.parameter_groups(), plan.freeze)
    store.file()  # refused for :memory: before the run's row, not after its envs are built
    run = store.create_run("adapt", plan.cfg.model_dump(mode="json"), plan.cfg.run.seed, parent=plan.source)
    if on_start:
        on_start(run)
    train_run(store, run, plan.cfg, policy, None, on_update, after=check)
    return run
