"""The presets (a run's scale) and the learned pretraining recipes a preset lays under them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from transfer.config.files import read_tree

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


# The PPO schedule an adaptation trains at: set by `transfer adapt` and `transfer sweep` from the
# preset they are given, never inherited from the source's pretraining. The paper's (the default,
# and the bench and paper presets'): rollouts of 128 steps from the first update (the paper's
# supplement, "Habitat Finetuning") and one minibatch, as procthor-rl's PPO (config/main.yaml:
# num_mini_batch 1, num_steps 128, update_repeats 4 = ppo.epochs). A preset that trains at another
# schedule says so here, and every table labels its agents (report.collect.adaptation_switches):
# smoke's is sized for tests; demo's keeps its minutes-scale adaptation updating often enough.
PAPER_ADAPT_SCHEDULE: dict[str, Any] = {"rollout_stages": [[128, 0]], "minibatches": 1}
ADAPT_SCHEDULES: dict[str, dict[str, Any]] = {
    "smoke": {"rollout_stages": [[16, 0]], "minibatches": 1},
    "demo": {"rollout_stages": [[32, 10_000], [64, 10_000], [128, 0]], "minibatches": 4},
}


def adapt_schedule(preset: str | None) -> dict[str, Any]:
    """The `ppo` keys of an adaptation's schedule under `preset` (None: the paper's)."""
    return dict(ADAPT_SCHEDULES.get(preset or "", PAPER_ADAPT_SCHEDULE))


# The learned recipe a preset pretrains with unless `transfer pretrain --paper` asks for the paper's
# (docs/notebook/2026-12-21-20-codebook-2m.md). Read by pretraining only: adapt and sweep take a
# preset's scale, and their model from the source. A preset without an entry pretrains with the
# paper's recipe.
RECIPES_DIR = Path(__file__).parent.parent / "recipes"
PRETRAIN_RECIPES: dict[str, Path] = {"bench": RECIPES_DIR / "bench.toml"}


def pretrain_recipe(preset: str | None, paper: bool) -> dict[str, Any]:
    """The config tree a pretrain run lays under its preset: that preset's learned recipe, or none
    (the paper's recipe) with `paper` or for a preset that has none."""
    path = None if paper or preset is None else PRETRAIN_RECIPES.get(preset)
    return read_tree(path) if path is not None else {}
