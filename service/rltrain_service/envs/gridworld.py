"""The seed document's GridWorld as a Gymnasium environment.

A ``size`` x ``size`` grid; the agent starts at (0, 0) and must reach (size-1, size-1). Actions are
0 = up, 1 = right, 2 = down, 3 = left; a move into a wall leaves the agent in place. Reaching the goal
pays +10 and terminates the episode, every other step costs -0.1, and the episode is truncated after
``max_steps`` steps. The observation is the cell index ``row * size + col``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

ACTION_NAMES = ("up", "right", "down", "left")
_MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))


class GridWorldEnv(gym.Env[np.int64, np.int64]):
    """The seed's GridWorld: start top-left, goal bottom-right, +10 at the goal, -0.1 per step."""

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, size: int = 4, max_steps: int = 100, render_mode: str | None = None):
        if size < 2:
            raise ValueError("size must be at least 2")
        if max_steps < 1:
            raise ValueError("max_steps must be at least 1")
        self.size = size
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(size * size)
        self.action_space = spaces.Discrete(4)
        self._row = 0
        self._col = 0
        self._steps = 0

    def _obs(self) -> np.int64:
        return np.int64(self._row * self.size + self._col)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._row, self._col, self._steps = 0, 0, 0
        return self._obs(), {}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}; expected 0..3")
        d_row, d_col = _MOVES[int(action)]
        self._row = min(max(self._row + d_row, 0), self.size - 1)
        self._col = min(max(self._col + d_col, 0), self.size - 1)
        self._steps += 1
        terminated = self._row == self.size - 1 and self._col == self.size - 1
        reward = 10.0 if terminated else -0.1
        truncated = not terminated and self._steps >= self.max_steps
        return self._obs(), reward, terminated, truncated, {}

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        rows = []
        for r in range(self.size):
            cells = []
            for c in range(self.size):
                if (r, c) == (self._row, self._col):
                    cells.append("A")
                elif (r, c) == (self.size - 1, self.size - 1):
                    cells.append("G")
                else:
                    cells.append(".")
            rows.append(" ".join(cells))
        return "\n".join(rows)


def register_gridworld() -> None:
    """Register ``GridWorld-v0`` with Gymnasium (idempotent)."""
    if "GridWorld-v0" not in gym.registry:
        gym.register(id="GridWorld-v0", entry_point="rltrain_service.envs.gridworld:GridWorldEnv")
