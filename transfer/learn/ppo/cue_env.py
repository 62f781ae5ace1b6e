"""A tiny memory task for checking a recurrent learner (PPO + GRU + episode masks).

The first frame shows a cue (the left or the right half lit); the frames after it are blank.
At the last step the agent is paid 1 for the action the cue named (RotateLeft for left,
RotateRight for right) and 0 otherwise. Without memory the best policy earns 0.5 a episode.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class CueMemoryEnv(gym.Env):
    metadata: dict[str, list[str]] = {"render_modes": []}

    def __init__(self, length: int = 4, size: int = 16) -> None:
        self.length, self.size = length, size
        self.observation_space = gym.spaces.Dict(
            {"rgb": gym.spaces.Box(0, 255, (size, size, 3), np.uint8), "goal": gym.spaces.Discrete(1)}
        )
        self.action_space = gym.spaces.Discrete(6)
        self._cue = 0
        self._t = 0

    def _frame(self) -> np.ndarray:
        img = np.zeros((self.size, self.size, 3), np.uint8)
        if self._t == 0:
            half = self.size // 2
            img[:, :half] = 255 if self._cue == 0 else 0
            img[:, half:] = 255 if self._cue == 1 else 0
        return img

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self._cue, self._t = int(self.np_random.integers(2)), 0
        return {"rgb": self._frame(), "goal": 0}, {}

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        self._t += 1
        done = self._t >= self.length
        right = int(action) == (1 if self._cue == 0 else 2)
        reward = float(right) if done else 0.0
        return (
            {"rgb": self._frame(), "goal": 0},
            reward,
            done,
            False,
            {"success": done and right, "steps": self._t},
        )


def make_cue_env() -> CueMemoryEnv:
    return CueMemoryEnv()
