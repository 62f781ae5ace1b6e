"""The config tree's schema: domain, model, ppo, run (and an adaptation's provenance). Frozen, extra keys forbidden;
every field's description is its documentation (docs/config.md is generated from them)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from domains import EPISODES_PER_HOUSE, MIN_STEPS_PER_HOUSE
from domains.reward import SEMANTIC_DOMAINS, Reward, Shaping
from transfer.config.models import Bottleneck
from transfer.config.weights import ORACLE_BACKBONES, WEIGHTS_READERS, BackboneName

# transfer/learn/teacher.py's make_teacher builds each
TeacherName = Literal["expert", "explorer", "frontier"]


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
        "near-uniform code probabilities, so the GRU input varies across observations by under 1% of its size (docs/notebook/2026-12-16-05b-codebook-starts-blind.md); "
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
    value_clip: bool = Field(
        True,
        description="Clip the value loss as PPO clips the ratio (the new value kept within ppo.clip of the rollout's, the larger "
        "error taken): the paper's, whose procthor-rl trains with allenact's PPO loss (use_clipped_value_loss=True). False: the "
        "plain squared error, as every run made before this switch existed trained (their stored configs read False).",
    )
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
