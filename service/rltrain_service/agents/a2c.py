"""Advantage Actor-Critic, synchronous (A2C; Mnih et al., 2016, https://arxiv.org/abs/1602.01783).

Every ``n_steps`` steps of ``n_envs`` environments, one gradient step on

    pg_loss = -(log pi(a|s) * A).mean()        with A from GAE (lambda = 1: n-step returns)
    v_loss  = (V(s) - returns)^2
    loss    = pg_loss - ent_coef * entropy + vf_coef * v_loss
"""

from __future__ import annotations

import torch
from pydantic import Field

from rltrain_service.agents.base import TrainingContext
from rltrain_service.agents.onpolicy import ActorCriticAgent, ActorCriticHyperparameters, VectorCollector
from rltrain_service.envs.catalog import make_vec_env


class A2CHyperparameters(ActorCriticHyperparameters):
    n_steps: int = Field(5, ge=1, le=100_000, description="Steps per environment between updates.")
    learning_rate: float = Field(7e-4, gt=0.0, le=1.0, description="RMSprop step size.")
    anneal_lr: bool = Field(False, description="Decay the learning rate linearly to 0 over the budget.")
    gae_lambda: float = Field(1.0, ge=0.0, le=1.0, description="GAE lambda (1: plain n-step returns).")
    normalize_advantage: bool = Field(False, description="Normalise advantages per update.")


class A2C(ActorCriticAgent):
    """Synchronous advantage actor-critic with GAE, for Discrete or continuous actions."""

    name = "a2c"
    description = "Advantage actor-critic: synchronous n-step updates over vectorised environments, GAE."
    paper = "https://arxiv.org/abs/1602.01783"
    Hyperparameters = A2CHyperparameters
    hp: A2CHyperparameters

    def make_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.RMSprop(self.model.parameters(), lr=self.hp.learning_rate, alpha=0.99, eps=1e-5)

    def learn(self, ctx: TrainingContext) -> None:
        hp, model = self.hp, self.model
        envs = make_vec_env(ctx.config.env, ctx.config.env_kwargs, hp.n_envs)
        collector = VectorCollector(envs, model, ctx, ctx.env_seed(self.seed))
        updates = 0
        while not ctx.done:
            lr = hp.learning_rate * ((1.0 - ctx.budget_used) if hp.anneal_lr else 1.0)
            self.set_learning_rate(lr)
            rollout = collector.collect(hp.n_steps, hp.gamma, hp.gae_lambda)
            if ctx.stopping:
                break
            valid = rollout.valid
            count = valid.sum().clamp(min=1.0)
            dist = model.distribution(rollout.observations)
            log_prob = model.log_prob(dist, rollout.actions)
            advantages = rollout.advantages
            if hp.normalize_advantage:
                mean = (advantages * valid).sum() / count
                std = (((advantages - mean) ** 2 * valid).sum() / count).sqrt()
                advantages = (advantages - mean) / (std + 1e-8)
            pg_loss = -(log_prob * advantages * valid).sum() / count
            v_loss = (((model.value(rollout.observations) - rollout.returns) ** 2) * valid).sum() / count
            entropy = (model.entropy(dist) * valid).sum() / count
            loss = pg_loss - hp.ent_coef * entropy + hp.vf_coef * v_loss
            self.gradient_step(loss)
            updates += 1
            if updates % 100 == 0:
                ctx.log_train(pg_loss=float(pg_loss.detach()), v_loss=float(v_loss.detach()),
                              entropy=float(entropy.detach()), learning_rate=lr)
        envs.close()
