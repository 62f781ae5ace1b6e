"""One config tree for every run: domain, model, ppo, run. Frozen, extra keys forbidden.

Split by job, each module its one owner; this package's names are theirs, re-exported so that callers
import `transfer.config` whatever module a name lives in:
- `models`: the models (CLI name, bottleneck, the paper's name);
- `weights`: where a backbone's weights come from, and which backbones read a file;
- `schema`: the pydantic tree, whose field descriptions are the config reference (docs/config.md);
- `schedule`: the staged rollout math;
- `presets`: each preset's scale and the learned pretraining recipes;
- `legacy`: what a config stored before a key existed trained with;
- `files`, `loading`: reading a file, and `load_config(preset, path, overrides)` with its way back.
"""

from transfer.config.files import read_tree
from transfer.config.legacy import stored_config
from transfer.config.loading import load_config, merge_trees, overrides_from_defaults
from transfer.config.models import BOTTLENECKS, MODELS, Bottleneck, bottleneck_of, paper_name
from transfer.config.presets import (
    ADAPT_SCHEDULES,
    PAPER_ADAPT_SCHEDULE,
    PRESETS,
    PRETRAIN_RECIPES,
    RECIPES_DIR,
    adapt_schedule,
    pretrain_recipe,
)
from transfer.config.schedule import rollout_length, rollout_start_at
from transfer.config.schema import (
    AdaptConfig,
    Config,
    DomainConfig,
    ModelConfig,
    PPOConfig,
    RewardConfig,
    RunConfig,
    TeacherName,
    is_oracle,
    observation_of,
)
from transfer.config.weights import (
    DEFAULT_WEIGHTS,
    ORACLE_BACKBONES,
    PACKAGED_PREFIX,
    SEG_CNN_WEIGHTS,
    SEM_CNN_WEIGHTS,
    WEIGHTS_DIR,
    WEIGHTS_READERS,
    BackboneName,
    other_weights,
    packaged_name,
    resolve_weights,
    shipped_weights,
    weights_file,
)

__all__ = [
    "ADAPT_SCHEDULES", "PAPER_ADAPT_SCHEDULE", "adapt_schedule",
    "AdaptConfig", "BOTTLENECKS", "BackboneName", "Bottleneck", "Config", "DEFAULT_WEIGHTS", "DomainConfig", "MODELS",
    "ModelConfig", "ORACLE_BACKBONES", "PACKAGED_PREFIX", "PPOConfig", "PRESETS", "PRETRAIN_RECIPES", "RECIPES_DIR",
    "RewardConfig", "RunConfig", "SEG_CNN_WEIGHTS", "SEM_CNN_WEIGHTS", "TeacherName", "WEIGHTS_DIR", "WEIGHTS_READERS",
    "bottleneck_of", "is_oracle", "load_config", "merge_trees", "observation_of", "other_weights", "overrides_from_defaults",
    "packaged_name", "paper_name", "pretrain_recipe", "read_tree", "resolve_weights", "rollout_length", "rollout_start_at",
    "shipped_weights", "stored_config", "weights_file",
]  # fmt: skip
