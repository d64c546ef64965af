"""Pieces every agent shares: hyperparameter bases, observation encoding, the replay buffer, evaluation."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Literal, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pydantic import BaseModel, ConfigDict, Field

from rltrain_service.agents.schedules import EpsilonSchedule


class Hyperparameters(BaseModel):
    """Base of every agent's hyperparameters: typed, bounded, unknown keys and NaN refused."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


#: Widths of an MLP's hidden layers, each bounded.
HiddenSizes = Annotated[list[Annotated[int, Field(ge=1, le=4096)]], Field(min_length=1, max_length=8)]


class ExplorationHyperparameters(Hyperparameters):
    """Epsilon-greedy exploration with one of the seed's three schedules."""

    exploration_schedule: Literal["linear", "exponential", "step"] = Field(
        "exponential", description="How epsilon decays: linear over the budget, or per episode."
    )
    exploration_initial_eps: float = Field(1.0, ge=0.0, le=1.0, description="Epsilon at the start.")
    exploration_final_eps: float = Field(0.01, ge=0.0, le=1.0, description="Epsilon never falls below this.")
    exploration_fraction: float = Field(
        1.0, gt=0.0, le=1.0, description="linear: the fraction of the budget over which epsilon decays."
    )
    exploration_decay: float = Field(
        0.995, gt=0.0, le=1.0, description="exponential: epsilon is multiplied by this after every episode."
    )
    exploration_drop_rate: float = Field(0.5, gt=0.0, le=1.0, description="step: the factor of each drop.")
    exploration_drop_every: int = Field(200, ge=1, le=1_000_000, description="step: episodes between drops.")

    def epsilon_schedule(self) -> EpsilonSchedule:
        return EpsilonSchedule(
            kind=self.exploration_schedule,
            start=self.exploration_initial_eps,
            end=self.exploration_final_eps,
            fraction=self.exploration_fraction,
            decay_rate=self.exploration_decay,
            drop_rate=self.exploration_drop_rate,
            drop_every=self.exploration_drop_every,
        )


def adam(params, lr: float, eps: float = 1e-8):
    """Adam, fused into one kernel per step where torch offers it on this device (fewer small CPU ops)."""
    import torch

    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr, eps=eps)


def clipped_adam_step(optimizer, params: list, max_grad_norm: float) -> None:
    """``clip_grad_norm_(params, max_grad_norm)`` then ``optimizer.step()``, with the same result.

    PPO takes a step for every minibatch of 256, and on small networks torch's Python around the fused
    Adam kernel costs more than the kernel: about 0.18 ms a step against 0.08 ms for the same kernel
    called here on the optimizer's own state (so checkpoints and ``state_dict`` do not change).
    ``tests/test_agents.py`` checks the two paths agree bit for bit. Anything else (no state yet, several
    parameter groups, another optimizer or Adam option, a torch without the kernel, parameters off the
    CPU) takes torch's path.
    """
    import torch

    group = optimizer.param_groups[0]
    states = [optimizer.state.get(p) for p in params]
    kernel = getattr(torch, "_fused_adam_", None)
    if (kernel is None or type(optimizer) is not torch.optim.Adam or len(optimizer.param_groups) != 1
            or not group.get("fused") or group["amsgrad"] or group["maximize"] or group["weight_decay"]
            or group.get("decoupled_weight_decay") or not all(states)
            or any(p.grad is None for p in params) or len(group["params"]) != len(params)
            or params[0].device.type != "cpu"):
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm, foreach=True)
        optimizer.step()
        return
    grads = [p.grad for p in params]
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, torch.clamp(max_grad_norm / (total + 1e-6), max=1.0))
    steps = [state["step"] for state in states]
    torch._foreach_add_(steps, 1)
    beta1, beta2 = group["betas"]
    kernel(params, grads, [state["exp_avg"] for state in states], [state["exp_avg_sq"] for state in states], [],
           steps, amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=0.0, eps=group["eps"],
           maximize=False, grad_scale=None, found_inf=None)


def flat_obs_dim(space: gym.Space) -> int:
    """Input width of a network for this observation space (Discrete is one-hot encoded)."""
    if isinstance(space, spaces.Discrete):
        return int(space.n)
    assert space.shape is not None, f"{space} has no shape"
    return int(np.prod(space.shape))


def encode_observations(space: gym.Space, observations: np.ndarray) -> np.ndarray:
    """A batch of raw observations as a float32 matrix, one row each (Discrete: one-hot)."""
    if isinstance(space, spaces.Discrete):
        index = np.asarray(observations, dtype=np.int64).reshape(-1) - int(space.start)
        out = np.zeros((index.shape[0], int(space.n)), dtype=np.float32)
        out[np.arange(index.shape[0]), index] = 1.0
        return out
    obs = np.asarray(observations, dtype=np.float32)
    return obs.reshape(obs.shape[0], -1)


class ReplayBatch(NamedTuple):
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminated: np.ndarray


class ReplayBuffer:
    """A fixed-size ring buffer of transitions, sampled uniformly.

    It stores ``terminated``, not ``done``: a transition cut off by a time limit still bootstraps from
    its next state, and only a real terminal state has no future value.
    """

    def __init__(self, capacity: int, obs_dim: int, rng: np.random.Generator):
        self.capacity = capacity
        self.observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.position = 0
        self.size = 0
        self._rng = rng

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, terminated: bool) -> None:
        i = self.position
        self.observations[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_observations[i] = next_obs
        self.terminated[i] = float(terminated)
        self.position = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def state(self) -> dict[str, np.ndarray]:
        """The filled part of the buffer, for checkpoints."""
        n = self.size
        return {"observations": self.observations[:n].copy(), "actions": self.actions[:n].copy(),
                "rewards": self.rewards[:n].copy(), "next_observations": self.next_observations[:n].copy(),
                "terminated": self.terminated[:n].copy()}

    def load_state(self, arrays: dict[str, np.ndarray], position: int, size: int) -> None:
        for name, values in arrays.items():
            getattr(self, name)[:size] = values
        self.position, self.size = position, size

    def sample(self, batch_size: int) -> ReplayBatch:
        idx = self._rng.integers(0, self.size, size=batch_size)
        return ReplayBatch(
            self.observations[idx],
            self.actions[idx],
            self.rewards[idx],
            self.next_observations[idx],
            self.terminated[idx],
        )


def evaluate_policy(
    act: Callable[[np.ndarray], np.ndarray], envs: gym.vector.VectorEnv, seed: int
) -> tuple[float, float, float]:
    """One episode per sub-environment of ``envs``, side by side, with a deterministic policy.

    ``act`` maps a batch of raw observations to a batch of actions. Returns (mean return, std, mean
    length). The vector env is reseeded from ``seed`` so every evaluation of a job starts alike; steps
    after a sub-env's episode ended (Gymnasium autoresets it) are not counted.
    """
    obs, _ = envs.reset(seed=seed)
    n = envs.num_envs
    returns = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    running = np.ones(n, dtype=bool)
    while running.any():
        obs, rewards, terminated, truncated, _ = envs.step(act(obs))
        returns += np.asarray(rewards, dtype=np.float64) * running
        lengths += running
        running &= ~(np.asarray(terminated) | np.asarray(truncated))
    return float(returns.mean()), float(returns.std()), float(lengths.mean())
