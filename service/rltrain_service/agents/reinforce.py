"""REINFORCE: Monte-Carlo policy gradient (Williams, 1992, https://doi.org/10.1007/BF00992696).

Each update plays one episode in each of ``n_envs`` environments side by side, computes the
discounted return G_t = r_t + gamma * G_{t+1} of every step, and ascends

    sum_t log pi(a_t | s_t) * (G_t - b(s_t))

where the baseline b is a learned state value when ``baseline`` is on (and 0 otherwise). An episode
cut off by a time limit is completed with the baseline's value of its last state (nothing without a
baseline): G at a truncated step is r + gamma * V(s_final).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from pydantic import Field

from rltrain_service.agents.base import TrainingContext
from rltrain_service.agents.common import encode_observations
from rltrain_service.agents.onpolicy import ActorCriticAgent, ActorCriticHyperparameters
from rltrain_service.envs.catalog import make_vec_env


class ReinforceHyperparameters(ActorCriticHyperparameters):
    n_envs: int = Field(8, ge=1, le=1024, description="Episodes played side by side per update.")
    learning_rate: float = Field(2e-3, gt=0.0, le=1.0, description="Adam step size.")
    baseline: bool = Field(True, description="Subtract a learned state value from the returns.")
    normalize_advantage: bool = Field(True, description="Normalise (G - b) over each update's steps.")
    vf_coef: float = Field(0.5, ge=0.0, le=10.0, description="Baseline loss weight.")
    max_episode_steps: int = Field(10_000, ge=1, le=1_000_000, description="Safety cap on one update's length.")


class Reinforce(ActorCriticAgent):
    """Monte-Carlo policy gradient with an optional learned baseline."""

    name = "reinforce"
    description = "REINFORCE: Monte-Carlo policy gradient over whole episodes, optional learned baseline."
    paper = "https://doi.org/10.1007/BF00992696"
    Hyperparameters = ReinforceHyperparameters
    hp: ReinforceHyperparameters
    rollout_field = "n_envs"

    @classmethod
    def rollout_samples(cls, hp: Any, max_episode_steps: int | None) -> int:
        """One whole episode per sub-env, up to the env's and the agent's step caps."""
        longest = hp.max_episode_steps if max_episode_steps is None else min(hp.max_episode_steps, max_episode_steps)
        return int(hp.n_envs * longest)

    def _play_episodes(self, envs, ctx: TrainingContext, seed: int | None):
        """One episode per sub-env; returns stacked (observations, actions, rewards, mask) over time."""
        model, gamma = self.model, self.hp.gamma
        raw, _ = envs.reset(seed=seed)
        obs = encode_observations(self.observation_space, raw)
        n = envs.num_envs
        running = np.ones(n, dtype=bool)
        episode_returns = np.zeros(n)
        episode_lengths = np.zeros(n, dtype=np.int64)
        steps: list[tuple[np.ndarray, torch.Tensor, np.ndarray, np.ndarray]] = []
        while running.any() and len(steps) < self.hp.max_episode_steps and not ctx.stop_requested:
            with torch.no_grad():
                action, _, _ = model.sample(model.tensor(obs))
            raw, env_rewards, terminated, truncated, _ = envs.step(model.env_actions(action))
            next_obs = encode_observations(self.observation_space, raw)
            env_rewards = np.asarray(env_rewards, dtype=np.float32) * running
            episode_returns += env_rewards
            episode_lengths += running
            rewards = env_rewards
            cut = truncated & ~terminated & running
            if self.hp.baseline and cut.any():
                with torch.no_grad():
                    rewards = rewards + gamma * model.value(model.tensor(next_obs)).cpu().numpy() * cut
            steps.append((obs, action, rewards, running.astype(np.float32)))
            ended = (terminated | truncated) & running
            n_running = int(running.sum())
            for i in np.flatnonzero(ended):
                ctx.episode_done(float(episode_returns[i]), int(episode_lengths[i]))
            running &= ~ended
            obs = next_obs
            ctx.step(n_running)
        if not steps:
            return None
        observations = np.stack([s[0] for s in steps])
        actions = torch.stack([s[1] for s in steps])
        rewards = np.stack([s[2] for s in steps])
        mask = np.stack([s[3] for s in steps])
        return observations, actions, rewards, mask

    def learn(self, ctx: TrainingContext) -> None:
        hp, model = self.hp, self.model
        envs = make_vec_env(ctx.config.env, ctx.config.env_kwargs, hp.n_envs)
        seed: int | None = ctx.env_seed(self.seed)
        updates = 0
        while not ctx.done:
            batch = self._play_episodes(envs, ctx, seed)
            seed = None  # later episodes continue the envs' random streams
            if batch is None or ctx.stopping:
                break
            observations, actions, rewards, mask = batch
            returns = np.zeros_like(rewards)
            g = np.zeros(rewards.shape[1], dtype=np.float32)
            for t in range(len(rewards) - 1, -1, -1):
                g = rewards[t] + hp.gamma * g * mask[t]
                returns[t] = g
            flat = mask.reshape(-1) > 0
            obs_t = model.tensor(observations.reshape(-1, observations.shape[-1])[flat])
            act_t = actions.reshape(-1, *actions.shape[2:])[model.tensor(flat)]
            ret_t = model.tensor(returns.reshape(-1)[flat])
            dist = model.distribution(obs_t)
            log_prob = model.log_prob(dist, act_t)
            values = model.value(obs_t)
            advantages = ret_t - values.detach() if hp.baseline else ret_t
            if hp.normalize_advantage and advantages.numel() > 1:
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
            pg_loss = -(log_prob * advantages).mean()
            v_loss = ((values - ret_t) ** 2).mean() if hp.baseline else torch.zeros(())
            entropy = model.entropy(dist).mean()
            loss = pg_loss + hp.vf_coef * v_loss - hp.ent_coef * entropy
            self.gradient_step(loss)
            updates += 1
            if updates % 10 == 0:
                ctx.log_train(pg_loss=float(pg_loss.detach()), v_loss=float(v_loss.detach()),
                              entropy=float(entropy.detach()))
        envs.close()
