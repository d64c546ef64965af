"""What the on-policy agents (REINFORCE, A2C, PPO) share: vectorised collection, GAE, actor-critic nets.

Collection runs ``n_envs`` environments through Gymnasium's vector API (its own vectorised
implementation where the env has one, e.g. CartPole). Gymnasium 1.x vector envs autoreset on the
*next* step: the step after an episode ends returns the first observation of the next episode, with
reward 0, and ignores the action. Such a step is not a transition; ``valid`` marks it 0, it is left out
of every loss and it is not counted as an environment step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple, cast

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from pydantic import Field
from torch import nn
from torch.distributions import Categorical, Normal

from rltrain_service.agents import backprop
from rltrain_service.agents.base import (
    CHECKPOINT_COPIES,
    WORKER_BASELINE_BYTES,
    Agent,
    ResourceEstimate,
    TrainingContext,
)
from rltrain_service.agents.common import (
    HiddenSizes,
    Hyperparameters,
    adam,
    clipped_adam_step,
    encode_observations,
    flat_obs_dim,
)
from rltrain_service.agents.networks import export_mlp, import_mlp, mlp


def bootstrap_truncated(rewards: np.ndarray, truncated: np.ndarray, terminated: np.ndarray,
                        final_values: np.ndarray, gamma: float) -> np.ndarray:
    """Fold the value of the state a time limit cut off into that step's reward: r + gamma * V(s_final)."""
    cut = truncated & ~terminated
    return rewards + gamma * final_values * cut


def compute_gae(rewards: np.ndarray, values: np.ndarray, episode_ends: np.ndarray, last_values: np.ndarray,
                gamma: float, gae_lambda: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation (Schulman et al., 2016, https://arxiv.org/abs/1506.02438).

    Arrays are (steps, envs). ``episode_ends[t]`` is true where step t ended an episode (terminated, or
    truncated with the bootstrap already folded into the reward), so nothing flows back across it.
    Returns (advantages, returns = advantages + values).
    """
    steps = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float32)
    last_gae = np.zeros(rewards.shape[1], dtype=np.float32)
    for t in range(steps - 1, -1, -1):
        next_values = last_values if t == steps - 1 else values[t + 1]
        not_end = 1.0 - episode_ends[t].astype(np.float32)
        delta = rewards[t] + gamma * next_values * not_end - values[t]
        last_gae = delta + gamma * gae_lambda * not_end * last_gae
        advantages[t] = last_gae
    return advantages, advantages + values


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs; a categorical head for Discrete actions, Gaussian for Box."""

    low: torch.Tensor  # Box actions: the bounds (buffers)
    high: torch.Tensor

    def __init__(self, observation_space: gym.Space, action_space: gym.Space, hidden: list[int],
                 activation: str = "tanh", log_std_init: float = 0.0):
        super().__init__()
        self.observation_space = observation_space
        self.action_space = action_space
        obs_dim = flat_obs_dim(observation_space)
        self.continuous = isinstance(action_space, spaces.Box)
        out = (int(np.prod(cast(spaces.Box, action_space).shape)) if self.continuous
               else int(cast(spaces.Discrete, action_space).n))
        self.actor = mlp(obs_dim, hidden, out, activation, out_gain=0.01)
        self.critic = mlp(obs_dim, hidden, 1, activation, out_gain=1.0)
        self.activation = activation
        self.actor_layers = backprop.linear_layers(self.actor)
        self.critic_layers = backprop.linear_layers(self.critic)
        if self.continuous:
            self.log_std = nn.Parameter(torch.full((out,), float(log_std_init)))
            box = cast(spaces.Box, action_space)
            # buffers, so that ``to(device)`` moves them; not state: checkpoints hold the bounds in the spec
            self.register_buffer("low", torch.as_tensor(box.low, dtype=torch.float32), persistent=False)
            self.register_buffer("high", torch.as_tensor(box.high, dtype=torch.float32), persistent=False)

    @property
    def device(self) -> torch.device:
        return self.actor_layers[0][0].device

    def tensor(self, array: np.ndarray) -> torch.Tensor:
        """A numpy batch as a tensor on the model's device (on the CPU: the same memory, no copy)."""
        return torch.from_numpy(array).to(self.device)

    def encode(self, observations: np.ndarray) -> torch.Tensor:
        return self.tensor(encode_observations(self.observation_space, observations))

    def distribution(self, obs: torch.Tensor):
        out = self.actor(obs)
        if self.continuous:
            return Normal(out, self.log_std.exp().expand_as(out))
        return Categorical(logits=out)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(actions, their log-probabilities, state values) for a batch, without modules or Distribution
        objects: this runs once per vector step, where their overhead costs more than the network itself.
        Call it under ``torch.no_grad()``."""
        out, _ = backprop.forward(self.actor_layers, obs, self.activation)
        if self.continuous:
            noise = torch.randn_like(out)
            actions = out + self.log_std.exp() * noise
            log_probs = (-0.5 * noise**2 - self.log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        else:
            log_all = torch.log_softmax(out, dim=-1)
            # Inverse-CDF sampling: one uniform draw per row against the cumulative probabilities.
            cdf = log_all.exp().cumsum(1)
            below = torch.rand(out.shape[0], 1, device=out.device) > cdf
            actions = below.sum(1).clamp_(max=out.shape[1] - 1)
            log_probs = log_all.gather(1, actions.unsqueeze(1)).squeeze(1)
        return actions, log_probs, self.value_no_grad(obs)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    @torch.no_grad()
    def value_no_grad(self, obs: torch.Tensor) -> torch.Tensor:
        """V(s) for a batch, outside autograd (collection, bootstrapping)."""
        return backprop.forward(self.critic_layers, obs, self.activation)[0].squeeze(-1)

    def log_prob(self, dist, actions: torch.Tensor) -> torch.Tensor:
        return dist.log_prob(actions).sum(-1) if self.continuous else dist.log_prob(actions)

    def entropy(self, dist) -> torch.Tensor:
        return dist.entropy().sum(-1) if self.continuous else dist.entropy()

    def env_actions(self, actions: torch.Tensor) -> np.ndarray:
        """What the environment receives: Gaussian samples clipped to the action bounds."""
        if self.continuous:
            return torch.clamp(actions, self.low, self.high).cpu().numpy()
        return actions.cpu().numpy()

    def greedy(self, observations: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out, _ = backprop.forward(self.actor_layers, self.encode(observations), self.activation)
            if self.continuous:
                return torch.clamp(out, self.low, self.high).cpu().numpy()
            return out.argmax(dim=1).cpu().numpy()

    def policy_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        tensors, layers = export_mlp(self.actor, "actor")
        critic, _ = export_mlp(self.critic, "critic")
        tensors.update(critic)
        observation: dict[str, Any] = {"type": "box"}
        if isinstance(self.observation_space, spaces.Discrete):
            observation = {"type": "one_hot", "n": int(self.observation_space.n),
                           "start": int(self.observation_space.start)}
        spec: dict[str, Any] = {"layers": layers, "activation": self.activation, "observation": observation}
        if self.continuous:
            tensors["log_std"] = self.log_std.detach().cpu().numpy().copy()
            box = cast(spaces.Box, self.action_space)
            spec.update(type="mlp_gaussian", low=box.low.tolist(), high=box.high.tolist())
        else:
            spec.update(type="mlp_categorical", n_actions=int(cast(spaces.Discrete, self.action_space).n))
        return tensors, spec

    def load_policy_tensors(self, tensors: dict[str, np.ndarray]) -> None:
        import_mlp(self.actor, "actor", tensors)
        import_mlp(self.critic, "critic", tensors)
        if self.continuous:
            with torch.no_grad():
                self.log_std.copy_(torch.from_numpy(np.asarray(tensors["log_std"])))


class ActorCriticHyperparameters(Hyperparameters):
    """What every actor-critic agent has: parallel envs, the networks, the loss weights."""

    n_envs: int = Field(8, ge=1, le=1024, description="Environments stepped side by side.")
    learning_rate: float = Field(1e-3, gt=0.0, le=1.0, description="Optimizer step size.")
    gamma: float = Field(0.99, ge=0.0, le=1.0, description="Discount factor.")
    ent_coef: float = Field(0.0, ge=0.0, le=10.0, description="Entropy bonus weight.")
    vf_coef: float = Field(0.5, ge=0.0, le=10.0, description="Value loss weight.")
    max_grad_norm: float = Field(0.5, gt=0.0, le=1e6, description="Clip the gradient's global norm to this.")
    hidden_sizes: HiddenSizes = Field([64, 64], description="Hidden layer widths (actor and critic each).")
    activation: Literal["tanh", "relu"] = Field("tanh", description="Hidden activation.")
    log_std_init: float = Field(0.0, ge=-20.0, le=5.0, description="Gaussian policies: initial log std.")


class ActorCriticAgent(Agent):
    """Base of the policy-gradient agents: an ``ActorCritic`` model, its optimizer, its portable policy."""

    observation_spaces = ("Box", "Discrete")
    action_spaces = ("Discrete", "Box")
    hp: ActorCriticHyperparameters

    #: The hyperparameter that sets how many samples a rollout holds (what a memory refusal names).
    rollout_field = "n_steps"

    @classmethod
    def rollout_samples(cls, hp: Any, max_episode_steps: int | None) -> int:
        """Samples one update holds: ``n_envs`` x ``n_steps`` (REINFORCE: whole episodes)."""
        return int(hp.n_envs * hp.n_steps)

    @classmethod
    def forward_samples(cls, hp: Any, max_episode_steps: int | None) -> int:
        """Samples one forward and backward pass takes at once (PPO: a minibatch; else the rollout)."""
        return cls.rollout_samples(hp, max_episode_steps)

    @classmethod
    def estimate_resources(cls, hp, observation_space, action_space, max_episode_steps=None) -> ResourceEstimate:
        networks = super().estimate_resources(hp, observation_space, action_space, max_episode_steps)
        obs_dim = flat_obs_dim(observation_space)  # a Discrete observation is one-hot: n floats
        # Per sample: the encoded observation (float32), the action, log-prob, value, reward, end and
        # valid flags, advantage and return.
        rollout = cls.rollout_samples(hp, max_episode_steps) * (4 * obs_dim + 40)
        # Activations of both networks, kept for the backward pass, and their gradients.
        activations = cls.forward_samples(hp, max_episode_steps) * 2 * sum(hp.hidden_sizes) * 4 * 3
        memory = WORKER_BASELINE_BYTES + rollout + activations + CHECKPOINT_COPIES * networks.checkpoint_bytes
        return ResourceEstimate(memory_bytes=memory, parameters=networks.parameters,
                                checkpoint_bytes=networks.checkpoint_bytes, memory_field=cls.rollout_field,
                                memory_what="the rollout and the activations of one update")

    def __init__(self, observation_space, action_space, hyperparameters, seed):
        super().__init__(observation_space, action_space, hyperparameters, seed)
        torch.manual_seed(seed)
        self.model = ActorCritic(observation_space, action_space, self.hp.hidden_sizes, self.hp.activation,
                                 self.hp.log_std_init)
        self.parameters = list(self.model.parameters())
        self.optimizer = self.make_optimizer()

    def make_optimizer(self) -> torch.optim.Optimizer:
        return adam(self.model.parameters(), lr=self.hp.learning_rate, eps=1e-5)

    def gradient_step(self, loss: torch.Tensor) -> None:
        """One optimizer step on ``loss``, with the gradient's global norm clipped to ``max_grad_norm``."""
        self.optimizer.zero_grad()
        loss.backward()
        clipped_adam_step(self.optimizer, self.parameters, self.hp.max_grad_norm)

    def set_learning_rate(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def predict(self, observations: np.ndarray) -> np.ndarray:
        return self.model.greedy(observations)

    def policy_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return self.model.policy_tensors()

    def load_policy_tensors(self, tensors: dict[str, np.ndarray]) -> None:
        self.model.load_policy_tensors(tensors)


class Rollout(NamedTuple):
    observations: torch.Tensor  # (steps * envs, obs_dim)
    actions: torch.Tensor
    log_probs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    values: torch.Tensor
    valid: torch.Tensor  # 1.0 for real transitions, 0.0 for autoreset steps


@dataclass
class VectorCollector:
    """Steps a vector env with a policy, tracks episode statistics, and builds GAE rollouts."""

    envs: gym.vector.VectorEnv
    model: ActorCritic
    ctx: TrainingContext
    seed: int

    def __post_init__(self) -> None:
        raw, _ = self.envs.reset(seed=self.seed)
        self.n = self.envs.num_envs
        self.obs = encode_observations(self.model.observation_space, raw)
        self.after_end = np.zeros(self.n, dtype=bool)  # this env's next step is an autoreset
        self.episode_returns = np.zeros(self.n)
        self.episode_lengths = np.zeros(self.n, dtype=np.int64)

    def _step(self, actions: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One vector step; returns (rewards, terminated, truncated, valid) and records finished episodes."""
        raw, rewards, terminated, truncated, _ = self.envs.step(self.model.env_actions(actions))
        return self._stepped(raw, rewards, terminated, truncated)

    def _stepped(self, raw: np.ndarray, rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``_step`` once its envs have stepped (by themselves, or with others': agents/packed.py)."""
        valid = ~self.after_end
        next_obs = encode_observations(self.model.observation_space, raw)
        rewards = np.asarray(rewards, dtype=np.float32) * valid
        ended = (terminated | truncated) & valid
        self.episode_returns += rewards
        self.episode_lengths += valid
        n_valid = int(valid.sum())
        for i in np.flatnonzero(ended):
            self.ctx.episode_done(float(self.episode_returns[i]), int(self.episode_lengths[i]))
        self.episode_returns[ended] = 0.0
        self.episode_lengths[ended] = 0
        self.after_end = ended
        self.final_obs = next_obs  # where a step ended an episode, this is its final observation
        self.obs = next_obs
        if n_valid:
            self.ctx.step(n_valid)
        return rewards, terminated & valid, truncated & valid, valid

    def collect(self, n_steps: int, gamma: float, gae_lambda: float) -> Rollout:
        model, obs_dim = self.model, self.obs.shape[1]
        observations = np.zeros((n_steps, self.n, obs_dim), dtype=np.float32)
        action_shape = (n_steps, self.n, *(cast(spaces.Box, model.action_space).shape if model.continuous else ()))
        device = model.device
        actions = torch.zeros(action_shape, dtype=torch.float32 if model.continuous else torch.int64, device=device)
        log_probs = torch.zeros((n_steps, self.n), device=device)
        values = np.zeros((n_steps, self.n), dtype=np.float32)
        rewards = np.zeros((n_steps, self.n), dtype=np.float32)
        ends = np.zeros((n_steps, self.n), dtype=bool)
        valid = np.zeros((n_steps, self.n), dtype=np.float32)
        for t in range(n_steps):
            observations[t] = self.obs
            with torch.no_grad():
                action, log_probs[t], value = model.sample(model.tensor(self.obs))
                values[t] = value.cpu().numpy()
            actions[t] = action
            r, terminated, truncated, ok = self._step(action)
            if truncated.any():
                final_values = model.value_no_grad(model.tensor(self.final_obs)).cpu().numpy()
                r = bootstrap_truncated(r, truncated, terminated, final_values, gamma)
            rewards[t], ends[t], valid[t] = r, terminated | truncated, ok
        last_values = model.value_no_grad(model.tensor(self.obs)).cpu().numpy()
        # An autoreset step's "next state" is a new episode: cut the recursion there as well.
        advantages, returns = compute_gae(rewards, values, ends | (valid == 0), last_values, gamma, gae_lambda)
        flat = (n_steps * self.n,)
        return Rollout(
            observations=model.tensor(observations.reshape(*flat, obs_dim)),
            actions=actions.reshape(*flat, *actions.shape[2:]),
            log_probs=log_probs.reshape(flat),
            advantages=model.tensor(advantages.reshape(flat)),
            returns=model.tensor(returns.reshape(flat)),
            values=model.tensor(values.reshape(flat)),
            valid=model.tensor(valid.reshape(flat)),
        )
