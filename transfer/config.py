"""One config tree for every run: domain, model, ppo, run. Frozen, extra keys forbidden.

`load_config(preset, path, overrides)` starts from a preset, merges a TOML/JSON/YAML file, then
`key=value` overrides (`ppo.lr=1e-4`); any typo or out-of-range value fails here, at load time,
with one line naming the key and what is allowed.
"""

from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from domains import EPISODES_PER_HOUSE, MIN_STEPS_PER_HOUSE
from domains.reward import SEMANTIC_DOMAINS, Reward, Shaping
from transfer.errors import UserError

# transfer/learn/teacher.py's make_teacher builds each
TeacherName = Literal["expert", "explorer", "frontier"]

# The models, their one source: CLI name -> (bottleneck, the paper's name). "none" is EmbCLIP.
MODELS: dict[str, tuple[str, str]] = {
    "baseline": ("none", "EmbCLIP"),
    "codebook": ("codebook", "EmbCLIP-Codebook"),
    "codebook-topk": ("codebook_topk", "EmbCLIP-Codebook (top-k)"),
    "codebook-nodropout": ("codebook_nodropout", "EmbCLIP-Codebook (no dropout)"),
    "codebook-visual": ("codebook_visual", "EmbCLIP-Codebook (visual)"),
    "ae": ("ae", "EmbCLIP-AE"),
}
BOTTLENECKS: tuple[str, ...] = tuple(b for b, _ in MODELS.values())
# = BOTTLENECKS (a test checks): a Literal for the type checker
Bottleneck = Literal["none", "codebook", "codebook_topk", "codebook_nodropout", "codebook_visual", "ae"]


def paper_name(bottleneck: str) -> str:
    """The paper's name of a model by its bottleneck ("none" -> "EmbCLIP")."""
    return next(name for b, name in MODELS.values() if b == bottleneck)


def bottleneck_of(model: str) -> str:
    """A CLI model name's bottleneck; UserError naming the allowed names."""
    if model not in MODELS:
        raise UserError(f"unknown model {model!r}; allowed: {', '.join(MODELS)}")
    return MODELS[model][0]


# Weights that ship in the package; each file's provenance (command, commit, frames) is in its metadata.
WEIGHTS_DIR = Path(__file__).parent / "weights"
# The shipped seg_cnn weights (`transfer backbone` remakes them; see transfer/jobs/visual_pretraining.py).
SEG_CNN_WEIGHTS = WEIGHTS_DIR / "seg_cnn.safetensors"
# The shipped sem_cnn weights, the distilled oracle (`transfer backbone --kind sem_cnn` remakes them; transfer/jobs/distill.py).
SEM_CNN_WEIGHTS = WEIGHTS_DIR / "sem_cnn.safetensors"
# The file each pretrained-here backbone loads when a config names none.
DEFAULT_WEIGHTS: dict[str, Path] = {"sem_cnn": SEM_CNN_WEIGHTS, "seg_cnn": SEG_CNN_WEIGHTS}


# How a config names a shipped weights file, whatever the working directory or install.
PACKAGED_PREFIX = "transfer/weights/"


def packaged_name(path: Path | str) -> str | None:
    """The file name when a config's weights path is spelled `transfer/weights/NAME` (a file of the package); else None."""
    text = Path(path).as_posix()
    name = text.removeprefix(PACKAGED_PREFIX)
    return name if text.startswith(PACKAGED_PREFIX) and name and "/" not in name else None


def resolve_weights(path: Path | str) -> Path:
    """A weights path as a config names it: `transfer/weights/NAME` is always the package's own file
    (so a recipe file or a shipped config finds it from any directory, editable install or not, and
    never another checkout's copy); any other path is read as given."""
    name = packaged_name(path)
    return WEIGHTS_DIR / name if name is not None else Path(path)


def weights_file(backbone: str, weights: Path | str | None) -> Path:
    """The file a pretrained-here backbone (sem_cnn, seg_cnn) loads: the one a config names, else its default."""
    return resolve_weights(weights) if weights is not None else DEFAULT_WEIGHTS[backbone]


def other_weights(model: dict) -> str | None:
    """For labels: how a (JSON) model config names a weights file that is not its backbone's default
    (the file name's stem for a packaged file, else the path as given); None for the default, and for
    backbones that have no default (their weights are always named, and labelled by the backbone)."""
    weights, default = model.get("backbone_weights"), DEFAULT_WEIGHTS.get(model.get("backbone", ""))
    if (
        weights is None
        or default is None
        or weights_file(model["backbone"], weights).resolve() == default.resolve()
    ):
        return None
    return Path(weights).stem if packaged_name(weights) is not None else str(weights)


def shipped_weights(model: dict) -> bool:
    """May an agent on this (JSON) model config ship? Its backbone's default weights, or a packaged
    `transfer/weights/NAME.safetensors` file of a backbone made here, spelled so that it is found anywhere."""
    weights = model.get("backbone_weights")
    if weights is None:
        return True
    name = packaged_name(weights)
    return (
        model.get("backbone") in DEFAULT_WEIGHTS
        and name is not None
        and name.endswith(".safetensors")
        and resolve_weights(weights).is_file()
    )


BackboneName = Literal[
    "sem_cnn", "seg_cnn", "random_cnn", "trained_cnn", "resnet18", "clip_rn50", "dinov2_vits14", "efficientnet_lite0", "semantic_oracle"
]  # fmt: skip
# Backbones that load a weights file named by model.backbone_weights (the others build or ship their own).
WEIGHTS_READERS = ("sem_cnn", "seg_cnn", "resnet18", "clip_rn50", "dinov2_vits14")
# Backbones that read privileged frames rather than RGB ones (domains.semantic): diagnostics, never defaults.
ORACLE_BACKBONES: dict[str, str] = {"semantic_oracle": "semantic"}


class _Config(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


# the reward's one source of fields and defaults (domains.reward): the config adds bounds and help
_PAPER_REWARD = Reward()


class RewardConfig(_Config):
    """The training reward; the defaults are the paper's (procthor-rl's training reward, as its code computes it)."""

    step_penalty: float = Field(_PAPER_REWARD.step_penalty, le=0, description="Added every step.")
    success: float = Field(_PAPER_REWARD.success, ge=0, description="Added when Done succeeds.")
    failed_stop: float = Field(
        _PAPER_REWARD.failed_stop,
        le=0,
        description="Added when Done fails (procthor-rl's failed_stop_reward; 0 in the paper).",
    )
    shaping_weight: float = Field(
        _PAPER_REWARD.shaping_weight, ge=0, description="Weight of the distance shaping."
    )
    shaping: Shaping = Field(
        _PAPER_REWARD.shaping,
        description="l2_positive_only: only a new closest straight-line distance to a goal's centre (the paper: procthor-rl trains "
        "with distance_type l2); delta: the change in geodesic distance, both ways; positive_only: only a new closest geodesic distance.",
    )
    coverage: float = Field(
        _PAPER_REWARD.coverage,
        ge=0,
        description="Exploration bonus weight (Ye et al. 2021 use 0.25): weight / visits to the agent's cell, times coverage_decay^t; 0: none (the paper).",
    )
    coverage_cell: float = Field(
        _PAPER_REWARD.coverage_cell, gt=0, le=100, description="Side of the coverage bonus's square cells, m."
    )
    coverage_decay: float = Field(
        _PAPER_REWARD.coverage_decay, gt=0, le=1, description="Per-step decay of the coverage bonus."
    )

    def to_reward(self) -> Reward:
        """The domain's reward object this config stands for (the same field names)."""
        return Reward(**self.model_dump())


class DomainConfig(_Config):
    name: str = Field("pybullet-houses", description="Domain to train in.")
    resolution: int = Field(64, ge=16, le=1024, description="Square frame size in pixels.")
    split: Literal["train", "val", "test"] = Field("train", description="Split episodes are drawn from.")
    episodes_per_house: int = Field(
        EPISODES_PER_HOUSE,
        ge=1,
        le=10_000,
        description="Training episodes in a house before a sampler moves on (building one costs ~25 steps).",
    )
    min_steps_per_house: int = Field(
        MIN_STEPS_PER_HOUSE,
        ge=0,
        le=1_000_000,
        description="And at least this many steps in it: a policy that calls Done at once would otherwise build a house every few steps.",
    )
    reward: RewardConfig = RewardConfig()
    failed_done_ends: bool = Field(
        True,
        description="False: a failed Done costs reward.failed_stop and the episode goes on (training envs only; evaluation always "
        "ends on Done). True: the paper.",
    )
    material_randomization: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="Probability that a training episode re-draws every object's colour and texture (training split of pybullet-houses "
        "only; evaluation never). procthor-rl, the paper's pretraining, re-draws materials in 80% of episodes (config/main.yaml: "
        "p_randomize_materials 0.8); 0 keeps each house's own look.",
    )
    curriculum: tuple[tuple[float, float, int], ...] = Field(
        (),
        description="(min, max start distance to the goal's reach region in m, env steps) stages for training resets; the last stage "
        "(0 steps) runs to the end; empty: the task's own starts (at least 0.5 m, no cap). A min below 0 allows starts already in reach.",
    )

    @model_validator(mode="after")
    def _curriculum_is_ordered(self) -> DomainConfig:
        for lo, hi, steps in self.curriculum:
            if not lo < hi or steps < 0:
                raise ValueError(f"curriculum stage ({lo}, {hi}, {steps}) needs min < max and steps >= 0")
        return self


class ModelConfig(_Config):
    bottleneck: Bottleneck = Field(
        "codebook",
        description="none is EmbCLIP; codebook is EmbCLIP-Codebook; the rest are the paper's ablations.",
    )
    backbone: BackboneName = Field(
        "random_cnn",
        description="Visual encoder giving a C x 7 x 7 map (random_cnn: frozen, its features cached in the rollout; see docs/agents-and-pretraining.md).",
    )
    backbone_weights: Path | None = Field(
        None,
        description=(
            "Local weights file for resnet18, clip_rn50, dinov2_vits14; for seg_cnn and sem_cnn, instead of the default shipped one "
            "(transfer/weights/NAME.safetensors names a shipped file from any directory; tables label the file)."
        ),
    )
    backbone_input: int = Field(
        64,
        ge=32,
        le=448,
        description="efficientnet_lite0 only: the side in px that frames are resized to before the encoder (the render stays at "
        "domain.resolution). 64 px at stage 4 probed best and costs least of the choices measured (docs/general-encoder.md).",
    )
    backbone_stage: int = Field(
        4,
        ge=2,
        le=7,
        description="efficientnet_lite0 only: the last of its 7 stages (0-based) whose map is the feature (4: 112 channels at stride 16; "
        "6: 320 channels at stride 32); 7: the 1280-channel head after stage 6.",
    )
    codebook_size: int = Field(256, ge=2, le=65536, description="K, number of latent codes.")
    code_dim: int = Field(10, ge=1, le=4096, description="D_c, dimension of each code.")
    codebook_dropout: float = Field(0.1, ge=0.0, lt=1.0, description="Dropout on the code probabilities.")
    codebook_temperature: float = Field(
        1.0,
        gt=0.0,
        le=1.0,
        description="Softmax temperature of the code scores (a lever, not the paper's: 1.0). At initialisation the paper's scorer gives "
        "near-uniform code probabilities, so the GRU input varies across observations by under 1% of its size (docs/learning.md); "
        "0.03 restores it to about half while about 58 codes stay in use.",
    )
    topk: int = Field(32, ge=1, description="Codes kept by the top-k gating ablation.")
    goal_dim: int = Field(32, ge=1, description="Goal embedding size.")
    action_dim: int = Field(6, ge=1, description="Previous-action embedding size (E = 32*7*7 + this).")
    hidden: int = Field(512, ge=8, description="GRU units.")

    @model_validator(mode="after")
    def _topk_fits(self) -> ModelConfig:
        if self.topk > self.codebook_size:
            raise ValueError(f"topk ({self.topk}) must not exceed codebook_size ({self.codebook_size})")
        return self

    @model_validator(mode="after")
    def _weights_are_read(self) -> ModelConfig:
        # A weights file the backbone never reads would still be stored with the run and look like provenance.
        if self.backbone_weights is not None and self.backbone not in WEIGHTS_READERS:
            raise ValueError(
                f"backbone {self.backbone} reads no backbone_weights (got {self.backbone_weights}); set model.backbone_weights=null, "
                f"or use a backbone that reads one: {', '.join(WEIGHTS_READERS)}"
            )
        return self


class PPOConfig(_Config):
    lr: float = Field(3e-4, gt=0, lt=1, description="Adam learning rate.")
    num_envs: int = Field(16, ge=1, le=256, description="Parallel environments.")
    workers: int = Field(
        2, ge=0, le=64, description="Sampler processes the environments are spread over (0: in this process)."
    )
    rollout_stages: tuple[tuple[int, int], ...] = Field(
        ((32, 1_000_000), (64, 1_000_000), (128, 0)),
        description="(rollout length, env steps) warm-up stages; the last stage (0 steps) runs to the end.",
    )
    total_steps: int = Field(2_000_000, ge=1, description="Env steps to train for.")
    epochs: int = Field(4, ge=1, le=64, description="PPO epochs per rollout.")
    minibatches: int = Field(
        1, ge=1, description="Minibatches per epoch (split over environments, whole sequences)."
    )
    gamma: float = Field(0.99, gt=0, le=1)
    gae_lambda: float = Field(0.95, ge=0, le=1)
    clip: float = Field(0.1, gt=0, lt=1, description="PPO ratio clip.")
    value_coef: float = Field(0.5, ge=0)
    entropy_coef: float = Field(0.01, ge=0)
    max_grad_norm: float = Field(0.5, gt=0)
    imitation_steps: int = Field(
        0,
        ge=0,
        description="Env steps of an imitation warm-up before PPO (DAgger: the privileged expert labels every visited state and acts with a "
        "probability falling from 1 to 0; the loss is behaviour cloning plus the value loss); 0: PPO from the first step, as in the paper.",
    )
    teacher: TeacherName = Field(
        "expert",
        description="The imitation warm-up's teacher: expert (the map-knowing shortest path) or explorer (visits rooms and looks round "
        "until the goal has been in view, then the expert's path) or frontier (walks to the frontiers of what it has seen, never the room "
        "layout, then the expert's path; transfer/learn/teacher.py). Read with imitation_steps > 0 or kickstart_coef > 0.",
    )
    rl_lr: float | None = Field(
        None,
        gt=0,
        lt=1,
        description="Adam learning rate once the imitation warm-up is over (PPO's own); None: ppo.lr throughout (the paper has no "
        "warm-up). Only read with imitation_steps > 0.",
    )
    lr_schedule: tuple[tuple[int, float], ...] = Field(
        (),
        description="(env step, lr) pairs, steps increasing: a PPO rollout that begins at or after a pair's step trains at its lr (the "
        "last such pair wins), e.g. [[1000000, 1e-4]] drops the lr at 1M (a lever, not the paper's: procthor-rl keeps one Adam lr); "
        "empty: ppo.rl_lr (or ppo.lr) throughout. Imitation rollouts keep ppo.lr.",
    )
    kickstart_coef: float = Field(
        0.0,
        ge=0,
        le=100,
        description="Weight of a cross-entropy to the teacher's action (ppo.teacher) on every state of the PPO rollouts, after the "
        "warm-up if there is one, else from the first step (Kickstarting, Schmitt et al. 2018): the teacher labels but never acts; "
        "0: none (the paper). An adaptation starts from 0 whatever its source used; --set ppo.kickstart_coef=W asks for it there.",
    )
    critic_warmup_steps: int = Field(
        0,
        ge=0,
        description="Env steps after the imitation warm-up in which only the critic learns (the policy acts and is left as it is), so "
        "PPO starts from a critic of the policy's own returns (PIRLNav's recipe); 0: none.",
    )
    stop_aux_coef: float = Field(
        0.0,
        ge=0,
        description="Weight of a supervised stop loss during training (a lever, not the paper's): class-balanced BCE of the actor's Done "
        "probability against the simulator's label of whether Done would succeed in each visited state; 0: none (the paper).",
    )
    goal_aux_coef: float = Field(
        0.0,
        ge=0,
        description="Weight of a supervised goal-in-view loss during pretraining (a lever, not the paper's): class-balanced BCE of a linear "
        "head on the goal-conditioned embedding (the adaptation module's output, before any bottleneck) against whether an instance of "
        "the goal shows in the frame (the simulator's segmentation); the head lives in the trainer and is not part of the agent; 0: none.",
    )
    bf16: bool = Field(
        False,
        description="bf16 autocast for the update, for CPUs with AMX or GPUs; convergence unchecked (10.7x slower on an AVX2-only CPU, see docs/benchmarks.md).",
    )
    sync_fraction: float = Field(
        1.0,
        gt=0,
        le=1,
        description="DD-PPO straggler rule with several ranks: a rank stops collecting (after at least a quarter of its rollout) once this "
        "fraction of ranks has finished theirs; 1.0 turns it off.",
    )

    @model_validator(mode="after")
    def _lr_schedule_is_ordered(self) -> PPOConfig:
        steps = [step for step, _ in self.lr_schedule]
        if any(step < 0 for step in steps) or steps != sorted(set(steps)):
            raise ValueError(f"lr_schedule's steps must be at least 0 and strictly increasing, got {steps}")
        if not all(0 < lr < 1 for _, lr in self.lr_schedule):
            raise ValueError(
                f"lr_schedule's lrs must lie in (0, 1), got {[lr for _, lr in self.lr_schedule]}"
            )
        return self


class RunConfig(_Config):
    seed: int = Field(0, ge=0, description="Seeds parameters, sampling and episodes.")
    checkpoint_every: int = Field(50_000, ge=1, description="Env steps between checkpoints.")
    eval_episodes: int = Field(20, ge=0, description="Val episodes scored at the end of training.")
    keep_checkpoints: int | None = Field(
        None,
        ge=1,
        description="Keep only this run's newest N checkpoints (older ones are deleted as new ones are saved), never one that an evaluation, "
        "an adaptation, a branch or a sweep trial names; None keeps all (the bench and paper presets, whose checkpoints are curve points).",
    )
    log_every: int = Field(1, ge=1, description="Updates between metric rows.")
    device: Literal["auto", "cpu", "cuda"] = Field(
        "cpu", description="Learner and acting device; auto takes CUDA when there is one."
    )
    dist_timeout_s: float = Field(
        120.0,
        gt=0,
        le=86_400,
        description="With several ranks: seconds a collective waits for a peer before the rank fails.",
    )


class AdaptConfig(_Config):
    """Where an adapted run comes from and what it keeps fixed (set by `transfer adapt`, not by hand)."""

    source: str = Field(description="The pretrain run adapted from.")
    checkpoint: int = Field(ge=0, description="Its checkpoint's step.")
    frozen: tuple[str, ...] = Field(description="Parameter groups kept bit-identical.")
    trainable: tuple[str, ...] = Field(description="Parameter groups finetuned.")
    goals_dropped: tuple[str, ...] = Field(
        (), description="Pretraining goal categories whose embedding rows were pruned."
    )


class Config(_Config):
    domain: DomainConfig = DomainConfig()
    model: ModelConfig = ModelConfig()
    ppo: PPOConfig = PPOConfig()
    run: RunConfig = RunConfig()
    adapt: AdaptConfig | None = None

    @model_validator(mode="after")
    def _oracle_has_its_frames(self) -> Config:
        if self.model.backbone in ORACLE_BACKBONES and self.domain.name not in SEMANTIC_DOMAINS:
            raise ValueError(
                f"backbone {self.model.backbone} reads semantic frames, which domain {self.domain.name} does not render; allowed: {', '.join(SEMANTIC_DOMAINS)}"
            )
        return self


def observation_of(model: ModelConfig) -> str:
    """What the frame slot must carry for a model: "rgb", or an oracle backbone's privileged frames."""
    return ORACLE_BACKBONES.get(model.backbone, "rgb")


def is_oracle(config: dict | Config) -> bool:
    """Whether a run's config trains on privileged perception (refused as a source unless asked, labelled in tables)."""
    model = config.model if isinstance(config, Config) else (config.get("model") or {})
    backbone = model.backbone if isinstance(model, ModelConfig) else model.get("backbone")
    return backbone in ORACLE_BACKBONES


def rollout_length(stages: tuple[tuple[int, int], ...] | list, step: int) -> int:
    """The staged rollout length (the paper's 32 -> 64 -> 128 warm-up) at env step `step`."""
    done = 0
    for length, steps in stages:
        if steps == 0 or step < done + steps:
            return int(length)
        done += steps
    return int(stages[-1][0])


def rollout_start_at(stages: tuple[tuple[int, int], ...] | list, num_envs: int, step: int) -> int:
    """The first env step at or after `step` that a rollout begins at, each rollout being
    `rollout_length * num_envs` steps (one process, or ranks the straggler rule did not cut short).
    The trainer keys the lr to a rollout's start (ppo.trainer.phase_lr), so a schedule pair at
    1,000,000 and a branch at the checkpoint of 1,001,472 change the lr of the very same updates."""
    at = 0
    while at < step:
        at += rollout_length(stages, at) * num_envs
    return at


PRESETS: dict[str, dict[str, Any]] = {
    # Seconds: for tests and the smoke check.
    "smoke": {
        "domain": {"resolution": 32},
        "model": {"hidden": 64, "codebook_size": 32, "topk": 8},
        "ppo": {"num_envs": 4, "workers": 1, "rollout_stages": [[16, 0]], "total_steps": 256, "epochs": 2},
        "run": {"checkpoint_every": 128, "eval_episodes": 2, "keep_checkpoints": 3},
    },
    # Minutes on this 2-core machine.
    "demo": {
        # Sized so that `make demo` (two pretrains, two adaptation sweeps, evaluations) fits in 30 min here.
        "ppo": {
            "num_envs": 16,
            "workers": 2,
            "rollout_stages": [[32, 10_000], [64, 10_000], [128, 0]],
            "total_steps": 32_000,
        },
        "run": {"checkpoint_every": 16_000, "eval_episodes": 20},
    },
    # A longer run for the learning-curve benchmark.
    "bench": {
        "ppo": {
            "num_envs": 16,
            "workers": 2,
            "rollout_stages": [[32, 100_000], [64, 100_000], [128, 0]],
            "total_steps": 2_000_000,
        },
        "run": {"checkpoint_every": 100_000, "eval_episodes": 50},
    },
    # The paper's settings (96 samplers, 435M steps, warm-up 1M + 1M): documented, not run here.
    "paper": {
        "ppo": {
            "num_envs": 96,
            "workers": 16,
            "rollout_stages": [[32, 1_000_000], [64, 1_000_000], [128, 0]],
            "total_steps": 435_000_000,
        },
        "run": {"checkpoint_every": 5_000_000, "eval_episodes": 200},
    },
}


# The learned recipe a preset pretrains with unless `transfer pretrain --paper` asks for the paper's
# (docs/learning.md section 20). Read by pretraining only: adapt and sweep take a preset's scale,
# and their model from the source. A preset without an entry pretrains with the paper's recipe.
RECIPES_DIR = Path(__file__).parent / "recipes"
PRETRAIN_RECIPES: dict[str, Path] = {"bench": RECIPES_DIR / "bench.toml"}


def pretrain_recipe(preset: str | None, paper: bool) -> dict[str, Any]:
    """The config tree a pretrain run lays under its preset: that preset's learned recipe, or none
    (the paper's recipe) with `paper` or for a preset that has none."""
    path = None if paper or preset is None else PRETRAIN_RECIPES.get(preset)
    return _read(path) if path is not None else {}


def overrides_from_defaults(config: dict[str, Any]) -> list[str]:
    """The `key=value` overrides that turn the defaults into `config` (a resolved config's JSON
    dump), one per leaf that differs: `load_config(overrides=...)` rebuilds it exactly."""
    out: list[str] = []

    def walk(default: Any, value: Any, key: str) -> None:
        if isinstance(default, dict) and isinstance(value, dict):
            for k in value:
                walk(default.get(k), value[k], f"{key}.{k}" if key else k)
        elif value != default:
            # A string stays bare unless `_parse_value` would read it as something else ("true", "3").
            text = json.dumps(value)
            if isinstance(value, str):
                try:
                    json.loads(value)
                except json.JSONDecodeError:
                    text = value
            out.append(f"{key}={text}")

    walk(Config().model_dump(mode="json"), config, "")
    return out


def merge_trees(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = merge_trees(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read(path: Path) -> dict[str, Any]:
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise UserError(f"cannot read config {path}: {e.strerror}") from None
    try:
        if path.suffix == ".toml":
            return tomllib.loads(text)
        if path.suffix == ".json":
            return json.loads(text)
        if path.suffix in (".yaml", ".yml"):
            import yaml  # optional: only for YAML configs

            return yaml.safe_load(text) or {}
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"config {path} is malformed: {e}") from None
    except ImportError:
        raise UserError(
            f"config {path}: YAML needs PyYAML (pip install pyyaml); allowed without it: .toml, .json"
        ) from None
    raise UserError(f"config {path}: unknown format {path.suffix!r}; allowed: .toml, .json, .yaml")


def _parse_value(text: str) -> Any:
    """`3e-4` -> float, `true` -> bool, `[[32, 0]]` -> list; anything else stays a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _set(tree: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node: Any = tree
    schema: Any = Config
    for i, key in enumerate(keys):
        fields = schema.model_fields if isinstance(schema, type) and issubclass(schema, BaseModel) else {}
        if key not in fields:
            where = ".".join(keys[:i]) or "the config"
            raise UserError(f"unknown config key {dotted!r}; allowed in {where}: {', '.join(fields)}")
        schema = fields[key].annotation
        if i == len(keys) - 1:
            node[key] = value
        else:
            node = node.setdefault(key, {})


def load_config(
    preset: str | None = None,
    path: Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    base: dict | None = None,
) -> Config:
    """Preset, then file, then `key=value` overrides, validated once at the end."""
    if preset is not None and preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    # Deep copies: overrides write into the tree, never into PRESETS.
    tree: dict[str, Any] = copy.deepcopy(merge_trees(base or {}, PRESETS[preset] if preset else {}))
    if path is not None:
        tree = merge_trees(tree, _read(Path(path)))
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"override {item!r} is not key=value (e.g. ppo.lr=1e-4)")
        _set(tree, key.strip(), _parse_value(value.strip()))
    try:
        return Config.model_validate(tree)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        # a whole-config check's input is the whole tree
        got = f" (got {first.get('input')!r})" if where else ""
        raise UserError(
            f"config{' ' + where if where else ''}: {first['msg'].removeprefix('Value error, ')}{got}"
        ) from None
