"""Proximal Policy Optimization (Schulman et al., 2017, https://arxiv.org/abs/1707.06347).

Collect ``n_steps`` from each of ``n_envs`` environments, compute GAE advantages, then for ``n_epochs``
passes over shuffled minibatches minimise

    pg_loss = -min(ratio * A, clip(ratio, 1 - clip_range, 1 + clip_range) * A)
    v_loss  = (V - returns)^2            (optionally clipped around the old values)
    loss    = pg_loss - ent_coef * entropy + vf_coef * v_loss

with advantage normalisation per minibatch, optional learning-rate and clip-range annealing, and an
early stop of the epochs once the approximate KL passes ``target_kl``.

``minibatch_loss`` is that loss written with autograd and ``torch.distributions``: the readable
reference, and the path that trains on any torch device (``Agent.autograd``). On the CPU,
``_minibatch_gradients`` sets the same gradients from a hand-written backward pass (``loss_gradients``,
``backprop``) at a fraction of the cost; ``tests/test_backprop.py`` holds the two equal.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, cast

import torch
from gymnasium import spaces
from pydantic import Field
from torch.distributions import Categorical, Normal

from rltrain_service.agents import backprop
from rltrain_service.agents.base import TrainingContext
from rltrain_service.agents.common import Hyperparameters as HyperparameterModel
from rltrain_service.agents.common import clipped_adam_step
from rltrain_service.agents.onpolicy import ActorCritic, ActorCriticAgent, ActorCriticHyperparameters, VectorCollector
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
        # The RL Zoo's CartPole settings (gamma 0.98, GAE lambda 0.8, minibatches of 256, linear decay of
        # the step size and the clip range) with four times the environments, 32x32 networks, a step size
        # of 2e-3 and 8 epochs: about twice SB3's env steps to solve, at an eighth of the cost per step
        # on a CPU (docs/benchmarks.md).
        "CartPole-v1": {"n_envs": 32, "n_steps": 16, "batch_size": 256, "n_epochs": 8, "learning_rate": 2e-3,
                        "hidden_sizes": [32, 32]},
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
    def forward_samples(cls, hp: Any, max_episode_steps: int | None) -> int:
        return int(min(hp.batch_size, cls.rollout_samples(hp, max_episode_steps)))

    @classmethod
    def check_hyperparameters(cls, hp: HyperparameterModel, observation_space: spaces.Space) -> None:
        assert isinstance(hp, PPOHyperparameters)
        if hp.n_envs * hp.n_steps > 1_000_000:
            raise ValueError("n_steps: n_envs * n_steps may be at most 1,000,000")

    def learn(self, ctx: TrainingContext) -> None:
        envs = make_vec_env(ctx.config.env, ctx.config.env_kwargs, self.hp.n_envs)
        try:
            self.train_from(ctx, VectorCollector(envs, self.model, ctx, ctx.env_seed(self.seed)),
                            torch.Generator().manual_seed(self.seed))
        finally:
            envs.close()

    def train_from(self, ctx: TrainingContext, collector: VectorCollector, generator: torch.Generator) -> None:
        """``learn``'s loop, from where ``collector`` (its environments) and ``generator`` (the minibatch
        shuffling) are: also how a pack's last seed goes on alone (``agents/packed.py``)."""
        hp = self.hp
        while not ctx.done:
            remaining = 1.0 - ctx.budget_used
            lr = hp.learning_rate * (remaining if hp.anneal_lr else 1.0)
            self.set_learning_rate(lr)
            clip = hp.clip_range * (remaining if hp.anneal_clip_range else 1.0)
            rollout = collector.collect(hp.n_steps, hp.gamma, hp.gae_lambda)
            if ctx.stopping:
                break
            stats = self._update(rollout, clip, generator)
            ctx.log_train(learning_rate=lr, clip_range=clip, **stats)

    def _update(self, rollout, clip: float, generator: torch.Generator) -> dict[str, float]:
        hp, model = self.hp, self.model
        index = torch.nonzero(rollout.valid).squeeze(1)  # autoreset steps are not transitions
        gradients = self._minibatch_gradients_autograd if self.autograd else self._minibatch_gradients
        n = index.numel()
        # Gathered once per minibatch, in one op: the four per-sample numbers, as contiguous rows.
        per_sample = torch.stack([rollout.log_probs, rollout.advantages, rollout.returns, rollout.values])
        one_hot = None
        if not model.continuous:
            one_hot = torch.zeros(rollout.actions.shape[0], int(cast(spaces.Discrete, model.action_space).n),
                                  device=rollout.actions.device)
            one_hot.scatter_(1, rollout.actions.unsqueeze(1), 1.0)
        terms: list[MinibatchTerms] = []
        for _ in range(hp.n_epochs):
            order = index[torch.randperm(n, generator=generator).to(index.device)]
            epoch_terms = []
            for start in range(0, n, hp.batch_size):
                mb = order[start : start + hp.batch_size]
                old_log_probs, advantages, returns, old_values = per_sample.index_select(1, mb).unbind(0)
                epoch_terms.append(gradients(
                    rollout.observations[mb], rollout.actions[mb], old_log_probs, advantages, returns, old_values,
                    clip, None if one_hot is None else one_hot[mb]))
                clipped_adam_step(self.optimizer, self.parameters, hp.max_grad_norm)
            terms += epoch_terms
            if hp.target_kl is not None and float(approx_kl(epoch_terms)) > hp.target_kl:
                break
        return update_stats(terms, clip)

    @torch.no_grad()
    def _minibatch_gradients(self, obs, actions, old_log_probs, advantages, returns, old_values,
                             clip: float, one_hot: torch.Tensor | None = None) -> MinibatchTerms:
        """Set the parameters' ``.grad`` to the gradient of the PPO loss on one minibatch.

        The chain rule is written out (see ``backprop`` and ``loss_gradients``); ``tests/test_backprop.py``
        checks it against autograd on the loss of this module's docstring. ``one_hot`` (discrete actions:
        the actions one-hot encoded, which ``_update`` builds once per rollout) is computed here when not
        given. Returns the per-sample terms the update's statistics are computed from (``update_stats``),
        once per update rather than per minibatch.
        """
        model = self.model
        out, actor_inputs = backprop.forward(model.actor_layers, obs, model.activation)
        values, critic_inputs = backprop.forward(model.critic_layers, obs, model.activation)
        if not model.continuous and one_hot is None:
            one_hot = torch.zeros_like(out).scatter_(1, actions.unsqueeze(1), 1.0)
        grads = loss_gradients(self.hp, model.continuous, out, values.squeeze(1), actions, old_log_probs,
                               advantages, returns, old_values, clip, model.log_std if model.continuous else None,
                               one_hot)
        if grads.log_std is not None:
            model.log_std.grad = grads.log_std
        backprop.backward(model.actor_layers, actor_inputs, grads.out, model.activation)
        backprop.backward(model.critic_layers, critic_inputs, grads.values.unsqueeze(1), model.activation)
        return grads.terms

    def _minibatch_gradients_autograd(self, obs, actions, old_log_probs, advantages, returns, old_values,
                                      clip: float, one_hot: torch.Tensor | None = None) -> MinibatchTerms:
        """``_minibatch_gradients`` through autograd: ``minibatch_loss(...).backward()``."""
        for p in self.parameters:
            p.grad = None
        loss, terms = minibatch_loss(self.hp, self.model, obs, actions, old_log_probs, advantages, returns,
                                     old_values, clip)
        loss.backward()
        return terms


def minibatch_loss(hp: PPOHyperparameters, model: ActorCritic, obs: torch.Tensor, actions: torch.Tensor,
                   old_log_probs: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
                   old_values: torch.Tensor, clip: float) -> tuple[torch.Tensor, MinibatchTerms]:
    """The PPO loss of one minibatch, as this module's docstring states it, with autograd; and the
    per-sample terms of the update's statistics (detached)."""
    out = model.actor(obs)
    if model.continuous:
        dist: Normal | Categorical = Normal(out, model.log_std.exp().expand_as(out))
        new_log_prob, entropy = dist.log_prob(actions).sum(-1), dist.entropy().sum(-1)
    else:
        dist = Categorical(logits=out)
        new_log_prob, entropy = dist.log_prob(actions), dist.entropy()
    log_ratio = new_log_prob - old_log_probs
    ratio = log_ratio.exp()
    if hp.normalize_advantage and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    unclipped = -advantages * ratio
    clipped = -advantages * torch.clamp(ratio, 1 - clip, 1 + clip)
    pg_loss = torch.max(unclipped, clipped).mean()
    values = model.critic(obs).squeeze(-1)
    if hp.clip_range_vf is not None:
        values = old_values + torch.clamp(values - old_values, -hp.clip_range_vf, hp.clip_range_vf)
    value_error = values - returns
    v_loss = (value_error**2).mean()
    loss = pg_loss - hp.ent_coef * entropy.mean() + hp.vf_coef * v_loss
    terms = MinibatchTerms(unclipped.detach(), clipped.detach(), value_error.detach(), ratio.detach(),
                           log_ratio.detach(), entropy.detach())
    return loss, terms


class LossGradients(NamedTuple):
    """d(loss)/d(actor output), d(loss)/d(value), d(loss)/d(log std) (Gaussian policies), and the
    per-sample terms of the update's statistics."""

    out: torch.Tensor
    values: torch.Tensor
    log_std: torch.Tensor | None
    terms: MinibatchTerms


def loss_gradients(hp: PPOHyperparameters, continuous: bool, out: torch.Tensor, values: torch.Tensor,
                   actions: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor,
                   returns: torch.Tensor, old_values: torch.Tensor, clip: float | torch.Tensor,
                   log_std: torch.Tensor | None, one_hot: torch.Tensor | None,
                   mask: torch.Tensor | None = None) -> LossGradients:
    """The gradient of the PPO loss (this module's docstring) with respect to the networks' outputs.

    One seed: ``out`` is ``(n, actions)`` and the per-sample tensors ``(n,)``. Packed seeds
    (``agents/packed.py``): a seed dimension first, ``out`` ``(S, n, actions)``, per-sample ``(S, n)``,
    ``clip`` ``(S, 1)``, ``log_std`` ``(S, 1, actions)``, and ``mask`` ``(S, n)``: 1 for a sample of that
    seed's minibatch, 0 for padding (seeds' minibatches differ in size, as their rollouts hold different
    numbers of autoreset steps). Every mean is then per seed, over its own samples.
    """
    if mask is None:
        n: int | torch.Tensor = out.shape[0]
        per_row: int | torch.Tensor = n
    else:
        n = mask.sum(-1, keepdim=True).clamp(min=1)  # a seed with no sample here takes no step
        per_row = n.unsqueeze(-1)
    if continuous:
        assert log_std is not None
        std = log_std.exp()
        z = (actions - out) / std  # the sampled noise, in units of std
        new_log_prob = (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        entropy: torch.Tensor | tuple[torch.Tensor, torch.Tensor]
        if mask is None:
            entropy = (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum().expand(out.shape[0])
        else:
            entropy = (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum(-1).expand(mask.shape)
    else:
        assert one_hot is not None
        log_p = torch.log_softmax(out, dim=-1)
        p = log_p.exp()
        new_log_prob = log_p.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        entropy = (p, log_p)  # the entropy itself is only needed for the statistics, unless ent_coef
    log_ratio = new_log_prob - old_log_probs
    ratio = log_ratio.exp()
    if hp.normalize_advantage:
        if mask is None:
            if out.shape[0] > 1:
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        else:
            assert isinstance(n, torch.Tensor)
            centred = (advantages - (advantages * mask).sum(-1, keepdim=True) / n) * mask
            std_a = (centred.square().sum(-1, keepdim=True) / (n - 1).clamp(min=1)).sqrt()
            advantages = torch.where(n > 1, centred / (std_a + 1e-8), advantages)
    negative_advantages = -advantages
    unclipped = negative_advantages * ratio
    clipped = negative_advantages * torch.clamp(ratio, 1 - clip, 1 + clip)  # type: ignore[arg-type]
    # d(pg_loss)/d(log pi(a|s)): where the clipped term is the larger one it is flat in the ratio.
    grad_log_prob = torch.where(unclipped >= clipped, unclipped, 0.0) / n
    if hp.clip_range_vf is not None:
        change = values - old_values
        predicted = old_values + torch.clamp(change, -hp.clip_range_vf, hp.clip_range_vf)
        value_flows = change.abs() < hp.clip_range_vf
    else:
        predicted, value_flows = values, None
    value_error = predicted - returns
    grad_values = (2.0 * hp.vf_coef / n) * value_error
    if value_flows is not None:
        grad_values = grad_values * value_flows
    if mask is not None:
        grad_log_prob = grad_log_prob * mask
        grad_values = grad_values * mask

    # loss = pg_loss - ent_coef * entropy + vf_coef * v_loss, back through each head.
    grad_log_std = None
    if continuous:
        # d log pi / d mean = z / std; d log pi / d log_std = z^2 - 1; d entropy / d log_std = 1.
        grad_out = grad_log_prob.unsqueeze(-1) * z / std
        grad_log_std = (grad_log_prob.unsqueeze(-1) * (z * z - 1.0)).sum(-2) - hp.ent_coef
    else:
        # d log pi(a) / d logits = onehot(a) - p; d entropy / d logits = -p (log p + entropy).
        assert one_hot is not None
        grad_out = grad_log_prob.unsqueeze(-1) * (one_hot - p)
        if hp.ent_coef:
            entropy_each = -(p * log_p).sum(-1)
            bonus = (hp.ent_coef / per_row) * p * (log_p + entropy_each.unsqueeze(-1))
            grad_out += bonus if mask is None else bonus * mask.unsqueeze(-1)
    return LossGradients(grad_out, grad_values, grad_log_std,
                         MinibatchTerms(unclipped, clipped, value_error, ratio, log_ratio, entropy))


UPDATE_STATS = ("pg_loss", "v_loss", "entropy", "approx_kl", "clip_frac")


class MinibatchTerms(NamedTuple):
    """What one minibatch leaves for the update's statistics, per sample."""

    unclipped: torch.Tensor  # -A * ratio
    clipped: torch.Tensor  # -A * clip(ratio)
    value_error: torch.Tensor
    ratio: torch.Tensor
    log_ratio: torch.Tensor
    entropy: torch.Tensor | tuple[torch.Tensor, torch.Tensor]  # per sample, or (p, log p) of a categorical


def approx_kl(terms: list[MinibatchTerms]) -> torch.Tensor:
    """The mean of (ratio - 1) - log ratio, an estimate of KL(old || new) (Schulman's k3), over the samples."""
    ratio = torch.cat([t.ratio for t in terms])
    return ((ratio - 1) - torch.cat([t.log_ratio for t in terms])).mean()


@torch.no_grad()
def update_stats(terms: list[MinibatchTerms], clip: float) -> dict[str, float]:
    """The update's losses, entropy, KL estimate and clip fraction: means over every sample of every
    minibatch of every epoch, computed once (per minibatch they would cost a dozen small ops each)."""
    if not terms:
        return dict.fromkeys(UPDATE_STATS, float("nan"))
    ratio = torch.cat([t.ratio for t in terms])
    pg_loss = torch.maximum(torch.cat([t.unclipped for t in terms]), torch.cat([t.clipped for t in terms])).mean()
    v_loss = torch.cat([t.value_error for t in terms]).square().mean()
    if isinstance(terms[0].entropy, tuple):
        p, log_p = (torch.cat(parts) for parts in zip(*(t.entropy for t in terms), strict=True))
        entropy = -(p * log_p).sum(1).mean()
    else:
        entropy = torch.cat([cast(torch.Tensor, t.entropy) for t in terms]).mean()
    clip_frac = ((ratio - 1).abs() > clip).float().mean()
    means = torch.stack([pg_loss, v_loss, entropy, approx_kl(terms), clip_frac]).tolist()
    return dict(zip(UPDATE_STATS, means, strict=True))
