"""The simulators, the ObjectNav task and its metrics.

Importing the package registers the gymnasium envs, so `gymnasium.make("domains:transfer/pybullet-houses-v0")`
(or `import domains` then `gymnasium.make("transfer/pybullet-houses-v0")`) works with nothing
else imported; the entry point is a string, so nothing heavy loads until an env is made.
"""

from __future__ import annotations

import gymnasium as gym

# = domains.registry.DOMAINS's keys (a test checks)
DOMAIN_NAMES: tuple[str, ...] = (
    "pybullet-houses",
    "sapien-scenes",
)
# House reuse, the one source for gymnasium clients and the project's own training config: building
# a house costs about 25 steps' time, so a fresh policy whose episodes end at once would otherwise
# spend its time building houses. A client can pass its own values to gymnasium.make.
EPISODES_PER_HOUSE = 8
MIN_STEPS_PER_HOUSE = 256

for _name in DOMAIN_NAMES:
    if f"transfer/{_name}-v0" not in gym.registry:
        gym.register(
            id=f"transfer/{_name}-v0",
            entry_point="domains.registry:gym_env",
            kwargs={
                "name": _name,
                "episodes_per_house": EPISODES_PER_HOUSE,
                "min_steps_per_house": MIN_STEPS_PER_HOUSE,
            },
            disable_env_checker=True,
        )
