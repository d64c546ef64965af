"""Advantage Actor-Critic, synchronous (A2C; Mnih et al., 2016, https://arxiv.org/abs/1602.01783).

Every ``n_steps`` steps of ``n_envs`` environments, one gradient step on

    pg_loss = -(log pi(a|s) * A).mean()        with A from GAE (lambda = 1: n-step returns)
    v_loss  = (V(s) - returns)^2
    loss    = pg_loss - ent_coef * entropy + vf_coef * v_loss
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field

from rltrain_service.agents.base import Agent, TrainingContext
from rltrain_service.agents.common import Hyperparameters
from rltrain_service.agents.onpolicy import ActorCritic, VectorCollector
from rltrain_service.envs.catalog import make_vec_env


class A2CHyperparameters(Hyperparameters):
    n_envs: int = Field(8, ge=1, le=1024, description="Environments stepped side by side.")
    n_steps: int = Field(5, ge=1, le=100_000, description="Steps per environment between updates.")
    learning_rate: float = Field(7e-4, gt=0.0, le=1.0, description="RMSprop step size.")
    anneal_lr: bool = Field(False, description="Decay the learning rate linearly to 0 over the budget.")
    gamma: float = Field(0.99, ge=0.0, le=1.0, description="Discount factor.")
    gae_lambda: float = Field(1.0, ge=0.0, le=1.0, description="GAE lambda (1: plain n-step returns).")
    normalize_advantage: bool = Field(False, description="Normalise advantages per update.")
    ent_coef: float = Field(0.0, ge=0.0, le=10.0, description="Entropy bonus weight.")
    vf_coef: float = Field(0.5, ge=0.0, le=10.0, description="Value loss weight.")
    max_grad_norm: float = Field(0.5, gt=0.0, le=1e6, description="Clip the gradient's global norm to this.")
    hidden_sizes: list[int] = Field([64, 64], min_length=1, max_length=8, description="Hidden layer widths.")
    activation: Literal["tanh", "relu"] = Field("tanh", description="Hidden activation.")
    log_std_init: float = Field(0.0, ge=-20.0, le=5.0, description="Gaussian policies: initial log std.")


class A2C(Agent):
    """Synchronous advantage actor-critic with GAE, for Discrete or continuous actions."""

    name = "a2c"
    description = "Advantage actor-critic: synchronous n-step updates over vectorised environments, GAE."
    paper = "https://arxiv.org/abs/1602.01783"
    Hyperparameters = A2CHyperparameters
    observation_spaces = ("Box", "Discrete")
    action_spaces = ("Discrete", "Box")
    hp: A2CHyperparameters

    @classmethod
    def check_hyperparameters(cls, hp: A2CHyperparameters, observation_space) -> None:
        if any(h < 1 or h > 4096 for h in hp.hidden_sizes):
            raise ValueError("hidden_sizes: every width must be between 1 and 4096")

    def __init__(self, observation_space, action_space, hyperparameters, seed):
        super().__init__(observation_space, action_space, hyperparameters, seed)
        torch.manual_seed(seed)
        self.model = ActorCritic(observation_space, action_space, self.hp.hidden_sizes, self.hp.activation,
                                 self.hp.log_std_init)
        self.optimizer = torch.optim.RMSprop(self.model.parameters(), lr=self.hp.learning_rate, alpha=0.99,
                                             eps=1e-5)

    def predict(self, observations: np.ndarray) -> np.ndarray:
        return self.model.greedy(observations)

    def learn(self, ctx: TrainingContext) -> None:
        hp, model = self.hp, self.model
        envs = make_vec_env(ctx.config.env, ctx.config.env_kwargs, hp.n_envs)
        collector = VectorCollector(envs, model, ctx, ctx.env_seed(self.seed))
        updates = 0
        while not ctx.done:
            lr = hp.learning_rate * ((1.0 - ctx.budget_used) if hp.anneal_lr else 1.0)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            rollout = collector.collect(hp.n_steps, hp.gamma, hp.gae_lambda)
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
            self.optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), hp.max_grad_norm)
            self.optimizer.step()
            updates += 1
            if updates % 100 == 0:
                ctx.log_train(pg_loss=float(pg_loss.detach()), v_loss=float(v_loss.detach()),
                              entropy=float(entropy.detach()), learning_rate=lr)
        envs.close()

    def policy_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return self.model.policy_tensors()

    def load_policy_tensors(self, tensors: dict[str, np.ndarray]) -> None:
        self.model.load_policy_tensors(tensors)
