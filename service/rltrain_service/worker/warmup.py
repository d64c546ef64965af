"""Pay a worker's one-time costs before its first job: lazy imports and torch's first calls.

A fresh process that trains for the first time imports Gymnasium's environment modules, builds
torch's optimizer machinery and runs each kernel for the first time; together that is a few tenths of
a second inside the first job's clock. Training every built-in agent for a few hundred steps in
memory, with hooks that keep nothing, moves that cost to the worker's start.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from rltrain.checkpoint import write_checkpoint
from rltrain_service.agents.base import NullHooks
from rltrain_service.agents.registry import AGENTS
from rltrain_service.agents.trainer import run_training
from rltrain_service.envs.catalog import env_spaces
from rltrain_service.jobs.resolve import resolve_hyperparameters
from rltrain_service.spec import CheckpointConfig, EvalConfig, JobSpec

log = logging.getLogger("rltrain.workers")

# (agent, env, steps): the default agents on the env most jobs use, each past its first update.
WARM_UP_RUNS = [("ppo", "CartPole-v1", 1200), ("a2c", "CartPole-v1", 200), ("reinforce", "CartPole-v1", 200),
                ("dqn", "CartPole-v1", 300), ("q_learning", "CartPole-v1", 200)]


class _DiscardingHooks(NullHooks):
    def checkpoint(self, kind: str, timestep: int, episode: int, eval_return: float | None,
                   tensors: dict[str, np.ndarray], metadata: dict[str, Any]) -> None:
        write_checkpoint(tensors, metadata)  # serialised as a job's would be, then dropped


def warm_up() -> float:
    """Train each of ``WARM_UP_RUNS`` briefly, evaluations and checkpoints included; return the seconds."""
    started = time.perf_counter()
    for agent, env, steps in WARM_UP_RUNS:
        hyperparameters = resolve_hyperparameters(AGENTS[agent], env, {}, env_spaces(env)[0]).model_dump(mode="json")
        if agent == "dqn":
            hyperparameters = {**hyperparameters, "learning_starts": 100, "train_freq": 100, "gradient_steps": 2}
        spec = JobSpec(agent=agent, env=env, hyperparameters=hyperparameters, seed=0, total_timesteps=steps,
                       eval=EvalConfig(every_timesteps=steps // 2, episodes=2),
                       checkpoint=CheckpointConfig(every_timesteps=steps // 2, every_seconds=None))
        run_training(spec, _DiscardingHooks())
    seconds = time.perf_counter() - started
    log.info("warm-up took %.2f s", seconds)
    return seconds
