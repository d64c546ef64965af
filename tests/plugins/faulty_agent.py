"""A test plugin (loaded through the ``plugins`` setting): an agent whose training raises (or hangs first).

It is how the end-to-end tests make a real worker process meet a failing job.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from rltrain_service.agents.base import TrainingContext
from rltrain_service.agents.q_learning import QLearning, QLearningHyperparameters
from rltrain_service.agents.registry import register_agent


class FaultyHyperparameters(QLearningHyperparameters):
    fail_after_steps: int = Field(50, ge=0, description="Raise after this many env steps.")
    allocate_bytes: int = Field(0, ge=0, description="First allocate (and touch) this many bytes.")
    hang_seconds: float = Field(0.0, ge=0, le=600, description="Then sleep this long, deaf to stop requests.")


@register_agent
class FaultyAgent(QLearning):
    name = "faulty"
    description = "Q-learning that raises after fail_after_steps steps (tests only)."
    Hyperparameters = FaultyHyperparameters

    def learn(self, ctx: TrainingContext) -> None:
        env = ctx.make_env()
        env.reset(seed=self.seed)
        while ctx.timesteps < self.hp.fail_after_steps:
            env.step(0)
            ctx.step()
        if self.hp.allocate_bytes:
            hog = np.ones(self.hp.allocate_bytes, dtype=np.uint8)
            del hog
        if self.hp.hang_seconds:
            time.sleep(self.hp.hang_seconds)  # a training step that never returns to the loop's stop check
        raise ValueError(f"deliberate failure after {ctx.timesteps} steps")
