"""Tabular Q-learning (Watkins & Dayan, 1992, https://doi.org/10.1007/BF00992698) and SARSA.

Q(s, a) <- Q(s, a) + alpha * [r + gamma * max_a' Q(s', a') - Q(s, a)], with epsilon-greedy exploration;
``variant="sarsa"`` uses the action actually taken next, Q(s', a'), in place of the max (Rummery &
Niranjan, 1994).
A terminal s' has no future value; a time-limit truncation still bootstraps from s'. Continuous
observations (CartPole) are discretised as in the seed document: each dimension is cut at
``np.linspace(low, high, bins)`` and ``np.digitize`` gives its bin, so each dimension has ``bins + 1`` cells.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pydantic import Field

from rltrain_service.agents.base import Agent, TrainingContext
from rltrain_service.agents.common import ExplorationHyperparameters
from rltrain_service.agents.common import Hyperparameters as HyperparameterModel
from rltrain_service.agents.schedules import exponential_decay

MAX_TABLE_STATES = 2_000_000


class QLearningHyperparameters(ExplorationHyperparameters):
    variant: Literal["q_learning", "sarsa"] = Field(
        "q_learning", description="q_learning bootstraps from max Q(s', .), sarsa from Q(s', a') of the next action."
    )
    learning_rate: float = Field(0.1, gt=0.0, le=1.0, description="alpha, the step size of the TD update.")
    learning_rate_decay: float = Field(
        1.0, gt=0.0, le=1.0, description="alpha is multiplied by this after every episode (1: constant)."
    )
    learning_rate_final: float = Field(0.0, ge=0.0, le=1.0, description="alpha never decays below this.")
    gamma: float = Field(0.95, ge=0.0, le=1.0, description="Discount factor.")
    bins: Annotated[int, Field(ge=0, le=100)] | list[Annotated[int, Field(ge=0, le=100)]] = Field(
        10, description="Box observations: cut points per dimension (bins + 1 cells), one number or one per dimension."
    )
    obs_low: list[float] | None = Field(
        None, max_length=64, description="Box observations: lowest cut point per dimension (default: the space's)."
    )
    obs_high: list[float] | None = Field(
        None, max_length=64, description="Box observations: highest cut point per dimension (default: the space's)."
    )


class QLearning(Agent):
    """Tabular Q-learning on discrete observations, or on continuous ones through binning."""

    name = "q_learning"
    description = "Tabular Q-learning with epsilon-greedy exploration; binning for Box observations."
    paper = "https://doi.org/10.1007/BF00992698"
    Hyperparameters = QLearningHyperparameters
    observation_spaces = ("Discrete", "Box")
    action_spaces = ("Discrete",)
    env_defaults = {
        # Coarse cart cells, finer pole cells, a faster epsilon schedule and a step size that decays
        # from 0.2 towards 0.01 (x0.999 per episode) instead of the seed's 10 cuts on every dimension
        # (whose 11**4 table stays near a mean of 90-290 after 5,000 episodes) and constant alpha, which
        # keeps relearning what it knows and falls back below 475: this reaches a 100-episode mean of
        # 475 within 5,000 episodes, as the seed promises (docs/benchmarks.md). The seed's own binning
        # is bins=10, obs_low=[-2.4, -3, -0.21, -3], obs_high=[2.4, 3, 0.21, 3], exploration_decay=0.9995.
        "CartPole-v1": {
            "gamma": 0.99,
            "learning_rate": 0.2,
            "learning_rate_decay": 0.999,
            "learning_rate_final": 0.01,
            "exploration_decay": 0.995,
            "bins": [1, 1, 6, 12],
            "obs_low": [-2.4, -3.0, -0.21, -2.0],
            "obs_high": [2.4, 3.0, 0.21, 2.0],
        },
    }
    hp: QLearningHyperparameters

    @classmethod
    def check_hyperparameters(cls, hp: HyperparameterModel, observation_space: gym.Space) -> None:
        assert isinstance(hp, QLearningHyperparameters)
        if not isinstance(observation_space, spaces.Box):
            return
        dims = int(np.prod(observation_space.shape))
        for name in ("obs_low", "obs_high"):
            given = getattr(hp, name)
            if given is not None and len(given) != dims:
                raise ValueError(f"{name}: needs {dims} values, one per observation dimension, got {len(given)}")
            if given is None:
                bound = observation_space.low if name == "obs_low" else observation_space.high
                if not np.all(np.isfinite(bound)):
                    raise ValueError(f"{name}: the observation space is unbounded; give {dims} finite values")
        low, high = cls._bounds(hp, observation_space)
        if np.any(low >= high):
            raise ValueError("obs_low: every value must be below the matching obs_high")
        if isinstance(hp.bins, list) and len(hp.bins) != dims:
            raise ValueError(f"bins: needs one number or {dims}, one per observation dimension, got {len(hp.bins)}")
        cells = int(np.prod([b + 1 for b in cls._bins_per_dim(hp, dims)], dtype=np.float64))
        if cells > MAX_TABLE_STATES:
            raise ValueError(f"bins: {cells:,} cells exceed the limit of {MAX_TABLE_STATES:,} states")

    @staticmethod
    def _bins_per_dim(hp: QLearningHyperparameters, dims: int) -> list[int]:
        return list(hp.bins) if isinstance(hp.bins, list) else [hp.bins] * dims

    @staticmethod
    def _bounds(hp: QLearningHyperparameters, space: spaces.Box) -> tuple[np.ndarray, np.ndarray]:
        low = np.asarray(hp.obs_low if hp.obs_low is not None else space.low.flatten(), dtype=np.float64)
        high = np.asarray(hp.obs_high if hp.obs_high is not None else space.high.flatten(), dtype=np.float64)
        return low, high

    def __init__(self, observation_space, action_space, hyperparameters, seed):
        super().__init__(observation_space, action_space, hyperparameters, seed)
        self.n_actions = int(action_space.n)
        if isinstance(observation_space, spaces.Discrete):
            self.edges: list[np.ndarray] | None = None
            self.n_states = int(observation_space.n)
            self.start = int(observation_space.start)
        else:
            low, high = self._bounds(self.hp, observation_space)
            per_dim = self._bins_per_dim(self.hp, len(low))
            self.edges = [np.linspace(lo, hi, b) for lo, hi, b in zip(low, high, per_dim, strict=True)]
            self.cells = [len(e) + 1 for e in self.edges]
            self.n_states = int(np.prod(self.cells))
            self.start = 0
        self.q_table = np.zeros((self.n_states, self.n_actions), dtype=np.float64)
        self.alpha = self.hp.learning_rate

    def alpha_at(self, episode: int) -> float:
        """The TD step size for an episode: decayed once per finished episode, as epsilon is."""
        return exponential_decay(episode, self.hp.learning_rate, self.hp.learning_rate_decay,
                                 min(self.hp.learning_rate_final, self.hp.learning_rate))

    def state_index(self, obs: Any) -> int:
        """The table row of one raw observation."""
        if self.edges is None:
            return int(obs) - self.start
        index = 0
        flat = np.asarray(obs, dtype=np.float64).reshape(-1)
        for value, edges, cells in zip(flat, self.edges, self.cells, strict=True):
            index = index * cells + int(np.digitize(value, edges))
        return index

    def predict(self, observations: np.ndarray) -> np.ndarray:
        rows = [self.state_index(obs) for obs in observations]
        return np.argmax(self.q_table[rows], axis=1)

    def td_update(self, state: int, action: int, reward: float, next_state: int, terminated: bool,
                  next_action: int | None = None) -> float:
        """One TD update; returns the TD error. A terminal next state has no future value.

        With ``next_action`` (SARSA) the target uses Q(s', a'); without it (Q-learning) max_a Q(s', a).
        """
        q = self.q_table
        next_value = q[next_state].max() if next_action is None else q[next_state, next_action]
        future = 0.0 if terminated else self.hp.gamma * next_value
        td_error = reward + future - q[state, action]
        q[state, action] += self.alpha * td_error
        return float(td_error)

    def learn(self, ctx: TrainingContext) -> None:
        hp, q, rng = self.hp, self.q_table, self.rng
        schedule = hp.epsilon_schedule()
        env = ctx.make_env()
        env.action_space.seed(self.seed)
        obs, _ = env.reset(seed=ctx.env_seed(self.seed))
        sarsa = hp.variant == "sarsa"

        def choose(state: int, epsilon: float) -> int:
            if rng.random() < epsilon:
                return int(rng.integers(self.n_actions))
            return int(np.argmax(q[state]))

        while not ctx.done:
            epsilon = schedule.value(ctx.episodes, ctx.budget_used)
            self.alpha = self.alpha_at(ctx.episodes)
            state = self.state_index(obs)
            action = choose(state, epsilon)
            episode_return, length, done = 0.0, 0, False
            while not done and not ctx.done:
                obs, reward, terminated, truncated, _ = env.step(action)
                next_state = self.state_index(obs)
                next_action = choose(next_state, epsilon)
                self.td_update(state, action, float(reward), next_state, terminated, next_action if sarsa else None)
                state, action = next_state, next_action
                episode_return += float(reward)
                length += 1
                done = terminated or truncated
                ctx.step()
            if done:
                ctx.episode_done(episode_return, length, epsilon=epsilon)
                obs, _ = env.reset()
        env.close()

    def policy_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        spec: dict[str, Any] = {"type": "q_table", "n_actions": self.n_actions}
        if self.edges is None:
            spec["observation"] = {"type": "discrete", "start": self.start}
        else:
            spec["observation"] = {"type": "bins", "edges": [e.tolist() for e in self.edges]}
        return {"q_table": self.q_table.copy()}, spec

    def load_policy_tensors(self, tensors: dict[str, np.ndarray]) -> None:
        self.q_table = np.array(tensors["q_table"], dtype=np.float64)
