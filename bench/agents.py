"""Our agents against Stable-Baselines3 on CartPole-v1, side by side in one process, plus our other agents.

Each run trains until its first evaluation (20 deterministic episodes on a separate env) averages at
least 475, or 100k steps (200k/500k for A2C/REINFORCE). Evaluations happen every 2,500 env steps on
both sides and their time is taken off the training clock.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch

from bench.common import Run, SolveClock
from rltrain_service.agents.base import NullHooks, TrainingConfig
from rltrain_service.agents.registry import AGENTS
from rltrain_service.agents.trainer import EVAL_SEED_OFFSET, run_training
from rltrain_service.envs.catalog import env_spaces
from rltrain_service.jobs.spec import resolve_hyperparameters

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


def ours(agent: str, seed: int, budget: int, env: str = "CartPole-v1", stop: float | None = 475.0,
         eval_every: int = EVAL_EVERY) -> tuple[Run, _Hooks]:
    hp = resolve_hyperparameters(AGENTS[agent], env, {}, env_spaces(env)[0])
    clock = SolveClock()
    hooks = _Hooks(clock)
    result = run_training(TrainingConfig(agent, env, {}, hp, seed=seed, total_timesteps=budget,
                                         eval_every_timesteps=eval_every, eval_episodes=EVAL_EPISODES,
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
    hp = resolve_hyperparameters(AGENTS["q_learning"], "GridWorld-v0", {}, env_spaces("GridWorld-v0")[0])
    clock = SolveClock()
    hooks = _Hooks(clock)
    run_training(TrainingConfig("q_learning", "GridWorld-v0", {}, hp, seed=seed, total_episodes=1000,
                                eval_every_timesteps=100, eval_episodes=1, stop_on_eval_return=9.5), hooks)
    return next((episode for episode, mean in hooks.episodes_at_eval if mean >= 9.5), None)


def q_learning_cartpole(seed: int, episodes: int = 5000) -> tuple[int | None, float]:
    """First training episode at which the mean return of the last 100 reaches 475, and the best mean."""
    hp = resolve_hyperparameters(AGENTS["q_learning"], "CartPole-v1", {}, env_spaces("CartPole-v1")[0])
    hooks = _Hooks(SolveClock())
    run_training(TrainingConfig("q_learning", "CartPole-v1", {}, hp, seed=seed, total_episodes=episodes,
                                eval_every_timesteps=None), hooks)
    returns = np.asarray(hooks.returns)
    means = np.convolve(returns, np.ones(100) / 100, mode="valid") if len(returns) >= 100 else np.array([0.0])
    hit = np.flatnonzero(means >= 475.0)
    return (int(hit[0]) + 100 if hit.size else None), float(means.max())


def torch_single_thread() -> None:
    torch.set_num_threads(1)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # pay torch's one-time optimizer import up front
