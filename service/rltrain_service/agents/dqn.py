"""Deep Q-Network (Mnih et al., 2015, https://www.nature.com/articles/nature14236).

A network Q(s, .) trained on minibatches from a replay buffer towards
    y = r + gamma * (1 - terminated) * max_a' Q_target(s', a')
with a separate target network copied (or polyak-averaged) from the online one. ``terminated`` and not
``done`` gates the bootstrap: a time-limit truncation still has future value. Options from later work:
double DQN (van Hasselt et al., 2016, https://arxiv.org/abs/1509.06461), Huber loss and gradient clipping.
"""

from __future__ import annotations

from typing import Any, Literal, cast

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from pydantic import Field

from rltrain_service.agents.base import (
    CHECKPOINT_COPIES,
    WORKER_BASELINE_BYTES,
    Agent,
    ResourceEstimate,
    TrainingContext,
)
from rltrain_service.agents.common import (
    ExplorationHyperparameters,
    HiddenSizes,
    ReplayBuffer,
    adam,
    encode_observations,
    flat_obs_dim,
)
from rltrain_service.agents.networks import export_mlp, import_mlp, mlp


def td_targets(rewards: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, gamma: float) -> torch.Tensor:
    """y = r + gamma * (1 - terminated) * next_q: no bootstrap from a terminal state, only from truncated ones."""
    return rewards + gamma * (1.0 - terminated) * next_q


class DQNHyperparameters(ExplorationHyperparameters):
    exploration_schedule: Literal["linear", "exponential", "step"] = Field(
        "linear", description="How epsilon decays: linear over the budget, or per episode."
    )
    exploration_final_eps: float = Field(0.04, ge=0.0, le=1.0, description="Epsilon never falls below this.")
    exploration_fraction: float = Field(
        0.16, gt=0.0, le=1.0, description="linear: the fraction of the budget over which epsilon decays."
    )
    learning_rate: float = Field(2.3e-3, gt=0.0, le=1.0, description="Adam step size.")
    gamma: float = Field(0.99, ge=0.0, le=1.0, description="Discount factor.")
    buffer_size: int = Field(100_000, ge=1, le=10_000_000, description="Replay buffer capacity, transitions.")
    learning_starts: int = Field(1000, ge=0, le=10_000_000, description="Env steps before the first update.")
    batch_size: int = Field(64, ge=1, le=8192, description="Transitions per gradient step.")
    train_freq: int = Field(256, ge=1, le=100_000, description="Env steps between training rounds.")
    gradient_steps: int = Field(128, ge=1, le=10_000, description="Gradient steps per training round.")
    target_update_interval: int = Field(
        10, ge=1, le=1_000_000, description="Env steps between target network updates."
    )
    tau: float = Field(1.0, gt=0.0, le=1.0, description="Target update: 1 copies, less is a polyak average.")
    double_q: bool = Field(False, description="Double DQN: the online net picks a', the target net scores it.")
    loss: Literal["huber", "mse"] = Field("huber", description="TD loss.")
    max_grad_norm: float = Field(10.0, gt=0.0, le=1e6, description="Clip the gradient's global norm to this.")
    hidden_sizes: HiddenSizes = Field([256, 256], description="Widths of the hidden layers.")
    log_interval: int = Field(1000, ge=1, le=1_000_000, description="Env steps between training metrics.")


class DQN(Agent):
    """DQN with replay buffer and target network, for Box or Discrete observations and Discrete actions."""

    name = "dqn"
    description = "Deep Q-Network: replay buffer, target network, epsilon-greedy; double DQN optional."
    paper = "https://www.nature.com/articles/nature14236"
    Hyperparameters = DQNHyperparameters
    observation_spaces = ("Box", "Discrete")
    action_spaces = ("Discrete",)
    env_defaults = {
        # The RL Zoo's CartPole settings with a 128x128 network, half the gradient steps and a step size of
        # 1e-3 instead of 2.3e-3: seeds 0-39 all solved within 100k steps (median about 50k); with 2.3e-3
        # seed 15 did not (best 286), nor seed 3 on another machine (see docs/benchmarks.md).
        "CartPole-v1": {"hidden_sizes": [128, 128], "gradient_steps": 64, "learning_rate": 1e-3},
    }
    hp: DQNHyperparameters

    @classmethod
    def estimate_resources(cls, hp, observation_space, action_space, max_episode_steps=None) -> ResourceEstimate:
        networks = super().estimate_resources(hp, observation_space, action_space, max_episode_steps)
        obs_dim = flat_obs_dim(observation_space)  # a Discrete observation is one-hot: n floats
        per_transition = 2 * obs_dim * 4 + 8 + 4 + 4  # obs and next obs (float32), action, reward, terminated
        buffer = hp.buffer_size * per_transition
        checkpoint = networks.checkpoint_bytes + buffer  # a checkpoint holds the filled buffer
        return ResourceEstimate(memory_bytes=WORKER_BASELINE_BYTES + buffer + CHECKPOINT_COPIES * checkpoint,
                                parameters=networks.parameters, checkpoint_bytes=checkpoint,
                                memory_field="buffer_size", checkpoint_field="buffer_size",
                                memory_what="the replay buffer and its checkpoints")

    def __init__(self, observation_space, action_space, hyperparameters, seed):
        super().__init__(observation_space, action_space, hyperparameters, seed)
        torch.manual_seed(seed)
        self.obs_dim = flat_obs_dim(observation_space)
        self.n_actions = int(action_space.n)
        self.q_net = mlp(self.obs_dim, self.hp.hidden_sizes, self.n_actions)
        self.target_net = mlp(self.obs_dim, self.hp.hidden_sizes, self.n_actions)
        self.target_net.load_state_dict(self.q_net.state_dict())
        self.optimizer = adam(self.q_net.parameters(), lr=self.hp.learning_rate)
        self.buffer: ReplayBuffer | None = None

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """A numpy batch on the networks' device (on the CPU: the same memory, no copy)."""
        return torch.from_numpy(array).to(self.device)

    def _encode(self, observations: np.ndarray) -> torch.Tensor:
        return self._tensor(encode_observations(self.observation_space, observations))

    def predict(self, observations: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.q_net(self._encode(observations)).argmax(dim=1).cpu().numpy()

    def _train_step(self, buffer: ReplayBuffer) -> tuple[float, float]:
        hp = self.hp
        batch = buffer.sample(hp.batch_size)
        obs = self._tensor(batch.observations)
        next_obs = self._tensor(batch.next_observations)
        actions = self._tensor(batch.actions)
        rewards = self._tensor(batch.rewards)
        terminated = self._tensor(batch.terminated)
        with torch.no_grad():
            next_q_target = self.target_net(next_obs)
            if hp.double_q:
                next_actions = self.q_net(next_obs).argmax(dim=1, keepdim=True)
                next_q = next_q_target.gather(1, next_actions).squeeze(1)
            else:
                next_q = next_q_target.max(dim=1).values
            td_target = td_targets(rewards, terminated, next_q, hp.gamma)
        q_values = self.q_net(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
        if hp.loss == "huber":
            td_loss = F.smooth_l1_loss(q_values, td_target)
        else:
            td_loss = F.mse_loss(q_values, td_target)
        self.optimizer.zero_grad()
        td_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.q_net.parameters(), hp.max_grad_norm)
        self.optimizer.step()
        return float(td_loss.detach()), float(q_values.detach().mean())

    def _update_target(self) -> None:
        with torch.no_grad():
            if self.hp.tau >= 1.0:
                self.target_net.load_state_dict(self.q_net.state_dict())
                return
            for target, online in zip(self.target_net.parameters(), self.q_net.parameters(), strict=True):
                target.mul_(1.0 - self.hp.tau).add_(online, alpha=self.hp.tau)

    def learn(self, ctx: TrainingContext) -> None:
        hp, rng = self.hp, self.rng
        schedule = hp.epsilon_schedule()
        if self.buffer is None:
            self.buffer = ReplayBuffer(hp.buffer_size, self.obs_dim, rng)
        buffer = self.buffer
        env = ctx.make_env()
        env.action_space.seed(self.seed)
        raw_obs, _ = env.reset(seed=ctx.env_seed(self.seed))
        obs = encode_observations(self.observation_space, np.asarray(raw_obs)[None])[0]
        episode_return, length = 0.0, 0
        losses: list[float] = []
        q_means: list[float] = []
        while not ctx.done:
            epsilon = schedule.value(ctx.episodes, ctx.budget_used)
            if rng.random() < epsilon:
                action = int(rng.integers(self.n_actions))
            else:
                with torch.no_grad():
                    action = int(self.q_net(self._tensor(obs)).argmax())
            raw_next, reward, terminated, truncated, _ = env.step(action)
            next_obs = encode_observations(self.observation_space, np.asarray(raw_next)[None])[0]
            buffer.add(obs, action, float(reward), next_obs, terminated)
            obs = next_obs
            episode_return += float(reward)
            length += 1
            ctx.step()
            t = ctx.timesteps
            if t > hp.learning_starts and t % hp.train_freq == 0 and not ctx.stopping:
                for _ in range(hp.gradient_steps):
                    loss, q_mean = self._train_step(buffer)
                    losses.append(loss)
                    q_means.append(q_mean)
            if t % hp.target_update_interval == 0:
                self._update_target()
            if t % hp.log_interval == 0 and losses:
                ctx.log_train(loss=float(np.mean(losses)), q_mean=float(np.mean(q_means)), epsilon=epsilon)
                losses.clear()
                q_means.clear()
            if terminated or truncated:
                ctx.episode_done(episode_return, length, epsilon=epsilon)
                raw_obs, _ = env.reset()
                obs = encode_observations(self.observation_space, np.asarray(raw_obs)[None])[0]
                episode_return, length = 0.0, 0
        env.close()

    def policy_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        tensors, layers = export_mlp(self.q_net, "q_net")
        target, _ = export_mlp(self.target_net, "target_net")
        tensors.update(target)
        observation: dict[str, Any] = {"type": "box"}
        if self.observation_space.__class__.__name__ == "Discrete":
            observation = {"type": "one_hot", "n": self.obs_dim,
                           "start": int(cast(spaces.Discrete, self.observation_space).start)}
        spec = {"type": "mlp_q", "layers": layers, "activation": "relu", "observation": observation,
                "n_actions": self.n_actions}
        return tensors, spec

    def training_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        tensors, meta = super().training_state()
        if self.buffer is not None:
            tensors.update({f"state.replay.{k}": v for k, v in self.buffer.state().items()})
            meta["replay"] = {"position": self.buffer.position, "size": self.buffer.size}
        return tensors, meta

    def load_training_state(self, tensors: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        super().load_training_state(tensors, meta)
        if "replay" in meta:
            self.buffer = ReplayBuffer(self.hp.buffer_size, self.obs_dim, self.rng)
            arrays = {k.removeprefix("state.replay."): v for k, v in tensors.items() if k.startswith("state.replay.")}
            self.buffer.load_state(arrays, **meta["replay"])

    def load_policy_tensors(self, tensors: dict[str, np.ndarray]) -> None:
        import_mlp(self.q_net, "q_net", tensors)
        if "target_net.0.weight" in tensors:
            import_mlp(self.target_net, "target_net", tensors)
        else:
            self.target_net.load_state_dict(self.q_net.state_dict())
