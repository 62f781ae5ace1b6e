"""What a config stored before a key existed trained with: one owner for the keys added since runs
were first stored, so every reader (the registry's rows, a checkpoint's config file, a shipped
agent) resumes, labels and pairs an old run as it trained, not at today's default."""

from __future__ import annotations

import copy
from typing import Any

# ppo key -> the value every run stored without it trained with. A key is listed here when its
# schema default is not what the code did before the key existed.
PPO_BEFORE: dict[str, Any] = {
    # Until 2026-12-25 the value loss was the plain squared error; the default is now the paper's clip.
    "value_clip": False,
}


def stored_config(config: dict[str, Any]) -> dict[str, Any]:
    """`config` (a run's stored JSON tree) with each key it predates set to what its run trained with.
    Configs without a `ppo` part (an evaluation's) come back unchanged."""
    ppo = config.get("ppo")
    if not isinstance(ppo, dict) or all(k in ppo for k in PPO_BEFORE):
        return config
    out = copy.copy(config)
    out["ppo"] = {**{k: v for k, v in PPO_BEFORE.items() if k not in ppo}, **ppo}
    return out
