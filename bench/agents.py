"""Our agents against Stable-Baselines3 on CartPole-v1, side by side in one process, plus our other agents.

Each run trains until its first evaluation (20 deterministic episodes on a separate env) averages at
least 475, or 100k steps (200k/500k for A2C/REINFORCE). Evaluations happen every 2,500 env steps on
both sides and their time is taken off the training clock.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from bench.common import Run, SolveClock
from rltrain_service.agents.base import NullHooks
from rltrain_service.agents.registry import AGENTS
from rltrain_service.agents.trainer import EVAL_SEED_OFFSET, run_training
from rltrain_service.envs.catalog import env_spaces
from rltrain_service.jobs.resolve import resolve_hyperparameters
from rltrain_service.spec import CheckpointConfig, EvalConfig, JobSpec

EVAL_EVERY = 2500
EVAL_EPISODES = 20


class _Hooks(NullHooks):
    def __init__(self, clock: SolveClock):
        self.clock = clock
        self.returns: list[float] = []
        self.episodes_at_eval: list[tuple[int, float]] = []

    def metric(self, kind, timestep, episode, values):
        if kind == "eval":
            self.clock.on_eval(timestep, values["eval_return_mean"], values["eval_seconds"])
            self.episodes_at_eval.append((episode, values["eval_return_mean"]))
        elif kind == "episode":
            self.returns.append(values["return"])


def _spec(agent: str, env: str, seed: int, eval_every: int | None, eval_episodes: int, **budget: Any) -> JobSpec:
    """The agent's resolved defaults on ``env``, with no periodic checkpoints (as a job spec would be)."""
    hp = resolve_hyperparameters(AGENTS[agent], env, {}, env_spaces(env)[0]).model_dump(mode="json")
    return JobSpec(agent=agent, env=env, hyperparameters=hp, seed=seed,
                   eval=EvalConfig(every_timesteps=eval_every, episodes=eval_episodes),
                   checkpoint=CheckpointConfig(every_seconds=None), **budget)


def ours(agent: str, seed: int, budget: int, env: str = "CartPole-v1", stop: float | None = 475.0,
         eval_every: int = EVAL_EVERY) -> tuple[Run, _Hooks]:
    clock = SolveClock()
    hooks = _Hooks(clock)
    result = run_training(_spec(agent, env, seed, eval_every, EVAL_EPISODES, total_timesteps=budget,
                                stop_on_eval_return=stop), hooks)
    return clock.finish(result.timesteps), hooks


def sb3(agent: str, seed: int, budget: int) -> Run:
    """Stable-Baselines3 with the RL Zoo's CartPole-v1 hyperparameters."""
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    clock = SolveClock()
    eval_env = gym.make("CartPole-v1")
    # Seeded once, as our evaluations are (trainer.EVAL_SEED_OFFSET): every later reset draws from this RNG,
    # so a seed's evaluations, and with them its time to solve, are the same run after run.
    eval_env.reset(seed=seed + EVAL_SEED_OFFSET)

    class Eval(BaseCallback):
        next_eval = EVAL_EVERY

        def _on_step(self) -> bool:
            if self.num_timesteps < self.next_eval:
                return True
            self.next_eval += EVAL_EVERY
            started = time.perf_counter()
            mean, _ = evaluate_policy(self.model, eval_env, n_eval_episodes=EVAL_EPISODES, deterministic=True)
            return not clock.on_eval(self.num_timesteps, float(mean), time.perf_counter() - started)

    if agent == "ppo":
        model = PPO("MlpPolicy", make_vec_env("CartPole-v1", n_envs=8, seed=seed), n_steps=32, batch_size=256,
                    gae_lambda=0.8, gamma=0.98, n_epochs=20, ent_coef=0.0, learning_rate=lambda f: f * 1e-3,
                    clip_range=lambda f: f * 0.2, seed=seed, device="cpu")
    else:
        model = DQN("MlpPolicy", gym.make("CartPole-v1"), learning_rate=2.3e-3, batch_size=64, buffer_size=100_000,
                    learning_starts=1000, gamma=0.99, target_update_interval=10, train_freq=256, gradient_steps=128,
                    exploration_fraction=0.16, exploration_final_eps=0.04, policy_kwargs={"net_arch": [256, 256]},
                    seed=seed, device="cpu")
    model.learn(total_timesteps=budget, callback=Eval())
    return clock.finish(model.num_timesteps)


def q_learning_gridworld(seed: int) -> int | None:
    """Training episodes until the greedy GridWorld policy is optimal (an evaluation of length 6)."""
    clock = SolveClock()
    hooks = _Hooks(clock)
    run_training(_spec("q_learning", "GridWorld-v0", seed, 100, 1, total_episodes=1000, stop_on_eval_return=9.5),
                 hooks)
    return next((episode for episode, mean in hooks.episodes_at_eval if mean >= 9.5), None)


def q_learning_cartpole(seed: int, episodes: int = 5000) -> tuple[int | None, float]:
    """First training episode at which the mean return of the last 100 reaches 475, and the best mean."""
    hooks = _Hooks(SolveClock())
    run_training(_spec("q_learning", "CartPole-v1", seed, None, 10, total_episodes=episodes), hooks)
    returns = np.asarray(hooks.returns)
    means = np.convolve(returns, np.ones(100) / 100, mode="valid") if len(returns) >= 100 else np.array([0.0])
    hit = np.flatnonzero(means >= 475.0)
    return (int(hit[0]) + 100 if hit.size else None), float(means.max())


def torch_single_thread() -> None:
    torch.set_num_threads(1)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # pay torch's one-time optimizer import up front
