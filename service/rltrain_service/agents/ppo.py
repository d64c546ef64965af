"""Proximal Policy Optimization (Schulman et al., 2017, https://arxiv.org/abs/1707.06347).

Collect ``n_steps`` from each of ``n_envs`` environments, compute GAE advantages, then for ``n_epochs``
passes over shuffled minibatches minimise

    pg_loss = -min(ratio * A, clip(ratio, 1 - clip_range, 1 + clip_range) * A)
    v_loss  = (V - returns)^2            (optionally clipped around the old values)
    loss    = pg_loss - ent_coef * entropy + vf_coef * v_loss

with advantage normalisation per minibatch, optional learning-rate and clip-range annealing, and an
early stop of the epochs once the approximate KL passes ``target_kl``.
"""

from __future__ import annotations

import numpy as np
import torch
from pydantic import Field

from rltrain_service.agents.base import TrainingContext
from rltrain_service.agents.onpolicy import ActorCriticAgent, ActorCriticHyperparameters, VectorCollector
from rltrain_service.envs.catalog import make_vec_env


class PPOHyperparameters(ActorCriticHyperparameters):
    n_steps: int = Field(32, ge=1, le=100_000, description="Steps per environment per rollout.")
    batch_size: int = Field(256, ge=1, le=1_000_000, description="Minibatch size.")
    n_epochs: int = Field(20, ge=1, le=1000, description="Passes over each rollout.")
    learning_rate: float = Field(1e-3, gt=0.0, le=1.0, description="Adam step size (start value if annealed).")
    anneal_lr: bool = Field(True, description="Decay the learning rate linearly to 0 over the budget.")
    gamma: float = Field(0.98, ge=0.0, le=1.0, description="Discount factor.")
    gae_lambda: float = Field(0.8, ge=0.0, le=1.0, description="GAE lambda.")
    clip_range: float = Field(0.2, gt=0.0, le=10.0, description="Policy ratio clip.")
    anneal_clip_range: bool = Field(True, description="Decay the clip range linearly to 0 over the budget.")
    clip_range_vf: float | None = Field(None, gt=0.0, le=1e6, description="Clip the value change; null: off.")
    normalize_advantage: bool = Field(True, description="Normalise advantages per minibatch.")
    target_kl: float | None = Field(None, gt=0.0, le=10.0, description="Stop the epochs past this KL; null: off.")


class PPO(ActorCriticAgent):
    """PPO with a clipped objective and GAE, for Discrete or continuous (Box) actions."""

    name = "ppo"
    description = "Proximal Policy Optimization: clipped objective, GAE, minibatch epochs; discrete or Gaussian."
    paper = "https://arxiv.org/abs/1707.06347"
    Hyperparameters = PPOHyperparameters
    env_defaults = {
        # The RL Zoo's CartPole settings with twice the environments and half the epochs: the same
        # sample budget per update at half the gradient steps (see docs/benchmarks.md).
        "CartPole-v1": {"n_envs": 16, "n_steps": 32, "batch_size": 256, "n_epochs": 10},
        "Pendulum-v1": {
            "n_envs": 4, "n_steps": 1024, "batch_size": 64, "n_epochs": 10, "learning_rate": 1e-3,
            "gamma": 0.9, "gae_lambda": 0.95, "clip_range": 0.2, "anneal_clip_range": False, "ent_coef": 0.0,
            "log_std_init": -0.5, "anneal_lr": True,
        },
        "Acrobot-v1": {"n_envs": 16, "n_steps": 256, "gamma": 0.99, "gae_lambda": 0.94, "n_epochs": 4,
                       "batch_size": 1024, "ent_coef": 0.0, "anneal_clip_range": False},
        "MountainCar-v0": {"n_envs": 16, "n_steps": 16, "gamma": 0.99, "gae_lambda": 0.98, "n_epochs": 4,
                           "batch_size": 256, "ent_coef": 0.0},
    }
    hp: PPOHyperparameters

    @classmethod
    def check_hyperparameters(cls, hp: PPOHyperparameters, observation_space) -> None:
        if hp.n_envs * hp.n_steps > 1_000_000:
            raise ValueError("n_steps: n_envs * n_steps may be at most 1,000,000")

    def learn(self, ctx: TrainingContext) -> None:
        hp, model = self.hp, self.model
        envs = make_vec_env(ctx.config.env, ctx.config.env_kwargs, hp.n_envs)
        collector = VectorCollector(envs, model, ctx, ctx.env_seed(self.seed))
        generator = torch.Generator().manual_seed(self.seed)
        while not ctx.done:
            remaining = 1.0 - ctx.budget_used
            lr = hp.learning_rate * (remaining if hp.anneal_lr else 1.0)
            self.set_learning_rate(lr)
            clip = hp.clip_range * (remaining if hp.anneal_clip_range else 1.0)
            rollout = collector.collect(hp.n_steps, hp.gamma, hp.gae_lambda)
            if ctx.stop_requested:
                break
            stats = self._update(rollout, clip, generator)
            ctx.log_train(learning_rate=lr, clip_range=clip, **stats)
        envs.close()

    def _update(self, rollout, clip: float, generator: torch.Generator) -> dict[str, float]:
        hp, model = self.hp, self.model
        index = torch.nonzero(rollout.valid).squeeze(1)  # autoreset steps are not transitions
        n = index.numel()
        stats: dict[str, list[float]] = {"pg_loss": [], "v_loss": [], "entropy": [], "approx_kl": [], "clip_frac": []}
        for _ in range(hp.n_epochs):
            order = index[torch.randperm(n, generator=generator)]
            epoch_kl = []
            for start in range(0, n, hp.batch_size):
                mb = order[start : start + hp.batch_size]
                obs = rollout.observations[mb]
                dist = model.distribution(obs)
                new_log_prob = model.log_prob(dist, rollout.actions[mb])
                log_ratio = new_log_prob - rollout.log_probs[mb]
                ratio = log_ratio.exp()
                advantages = rollout.advantages[mb]
                if hp.normalize_advantage and mb.numel() > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                pg_loss = torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()
                new_values = model.value(obs)
                if hp.clip_range_vf is not None:
                    old = rollout.values[mb]
                    new_values = old + torch.clamp(new_values - old, -hp.clip_range_vf, hp.clip_range_vf)
                v_loss = ((new_values - rollout.returns[mb]) ** 2).mean()
                entropy = model.entropy(dist).mean()
                loss = pg_loss - hp.ent_coef * entropy + hp.vf_coef * v_loss
                self.gradient_step(loss)
                with torch.no_grad():
                    approx_kl = float(((ratio - 1) - log_ratio).mean())
                    stats["clip_frac"].append(float(((ratio - 1).abs() > clip).float().mean()))
                stats["pg_loss"].append(float(pg_loss.detach()))
                stats["v_loss"].append(float(v_loss.detach()))
                stats["entropy"].append(float(entropy.detach()))
                stats["approx_kl"].append(approx_kl)
                epoch_kl.append(approx_kl)
            if hp.target_kl is not None and np.mean(epoch_kl) > hp.target_kl:
                break
        return {k: float(np.mean(v)) for k, v in stats.items() if v}
