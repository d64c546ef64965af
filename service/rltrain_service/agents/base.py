"""The agent interface and the training context through which the worker drives every agent.

An agent's ``learn(ctx)`` loop calls ``ctx.step()`` once per environment step and
``ctx.episode_done()`` once per finished episode, and returns when ``ctx.done`` turns true. The context
runs evaluations and checkpoints when they fall due and asks its ``TrainingHooks`` (the worker's side)
whether to stop, in the spirit of Stable-Baselines3's callbacks.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import gymnasium as gym
import numpy as np
import torch

from rltrain_service.agents.common import Hyperparameters as HyperparameterModel
from rltrain_service.spec import JobSpec


class TrainingHooks(Protocol):
    """What the worker offers a training run. Agents never see this directly."""

    def metric(self, kind: str, timestep: int, episode: int, values: dict[str, float]) -> None: ...

    def checkpoint(self, kind: str, timestep: int, episode: int, eval_return: float | None,
                   tensors: dict[str, np.ndarray], metadata: dict[str, Any]) -> None: ...

    def progress(self, timestep: int, episode: int) -> None: ...

    def should_stop(self) -> bool: ...

    def checkpoint_before_stop(self) -> bool:
        """After a stop request: save a resumable checkpoint first (shutdown, pause) or not (cancel)."""
        ...


class NullHooks:
    """Hooks that keep nothing and never stop a run: a base for in-memory runs (warm-up, benchmarks)."""

    def metric(self, kind: str, timestep: int, episode: int, values: dict[str, float]) -> None:
        pass

    def checkpoint(self, kind: str, timestep: int, episode: int, eval_return: float | None,
                   tensors: dict[str, np.ndarray], metadata: dict[str, Any]) -> None:
        pass

    def progress(self, timestep: int, episode: int) -> None:
        pass

    def should_stop(self) -> bool:
        return False

    def checkpoint_before_stop(self) -> bool:
        return False


@dataclass
class TrainingResult:
    timesteps: int
    episodes: int
    last_eval_return: float | None
    best_eval_return: float | None
    solved: bool
    mean_return_last_100: float | None
    stopped: bool


#: What a worker process holds before any job (Python, torch, Gymnasium, SQLAlchemy): part of every
#: job's memory estimate, and of the memory limit its worker runs it under.
WORKER_BASELINE_BYTES = 400 * 2**20
#: A checkpoint write holds its tensors, their serialised bytes and the database driver's copy at once.
CHECKPOINT_COPIES = 3


def jobs_memory_bytes(estimates: Iterable[int]) -> int:
    """What one worker process needs to train these jobs at once (a pack of seeds), from each job's
    estimate: the process's baseline once, and each job's own share (its estimate less the baseline every
    estimate includes)."""
    return WORKER_BASELINE_BYTES + sum(max(estimate - WORKER_BASELINE_BYTES, 0) for estimate in estimates)


@dataclass(frozen=True)
class ResourceEstimate:
    """What a job would need (``Agent.estimate_resources``), checked against the limits at submission."""

    memory_bytes: int  # peak of its worker process: the baseline, buffers, rollouts, checkpoint copies
    parameters: int  # network parameters, every network
    checkpoint_bytes: int  # its largest checkpoint
    memory_field: str = "hidden_sizes"  # the hyperparameter a memory refusal names
    checkpoint_field: str = "hidden_sizes"  # the hyperparameter a checkpoint-size refusal names
    memory_what: str = "the networks and their checkpoints"  # what takes the memory, in words


class Agent(ABC):
    """Base of all agents. Subclasses set the class attributes and implement the abstract methods."""

    name: ClassVar[str]
    description: ClassVar[str]
    paper: ClassVar[str]
    Hyperparameters: ClassVar[type[HyperparameterModel]]
    #: Tuned defaults per environment id, applied under the user's own values.
    env_defaults: ClassVar[dict[str, dict[str, Any]]] = {}
    observation_spaces: ClassVar[tuple[str, ...]]
    action_spaces: ClassVar[tuple[str, ...]]

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 hyperparameters: HyperparameterModel, seed: int):
        self.observation_space = observation_space
        self.action_space = action_space
        self.hp = hyperparameters
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        #: The torch generator this agent's sampling draws from; None: torch's global one. A packed seed
        #: (``agents/packed.py``) has its own, and its checkpoints hold that one's state.
        self.torch_generator: Any = None
        #: Where the networks live and train (``to``); the CPU until the trainer moves the agent.
        self.device = torch.device("cpu")
        #: Take each loss's autograd path (the readable reference, and what runs on any torch device)
        #: rather than a hand-written CPU backward pass, where the agent has one. ``to`` sets it: True off
        #: the CPU. Tests set it on the CPU to hold the two paths equal.
        self.autograd = False

    def to(self, device: torch.device) -> Agent:
        """Move the agent's networks (every ``torch.nn.Module`` attribute) to ``device``; later tensors
        follow ``self.device``. Call it before training starts, while optimizers hold no state."""
        self.device = torch.device(device)
        self.autograd = self.device.type != "cpu"
        for value in vars(self).values():
            if isinstance(value, torch.nn.Module):
                value.to(self.device)
        return self

    @classmethod
    def unsupported_reason(cls, observation_space: gym.Space, action_space: gym.Space) -> str | None:
        """Why this agent cannot train on these spaces, or None when it can."""
        obs_kind, act_kind = type(observation_space).__name__, type(action_space).__name__
        if obs_kind not in cls.observation_spaces:
            return f"agent '{cls.name}' needs a {' or '.join(cls.observation_spaces)} observation space, not {obs_kind}"
        if act_kind not in cls.action_spaces:
            return f"agent '{cls.name}' needs a {' or '.join(cls.action_spaces)} action space, not {act_kind}"
        return None

    @classmethod
    def check_hyperparameters(cls, hp: HyperparameterModel, observation_space: gym.Space) -> None:
        """Raise ``ValueError`` naming a field when values conflict with the environment. Default: none."""
        return None

    @classmethod
    def estimate_resources(cls, hp: HyperparameterModel, observation_space: gym.Space, action_space: gym.Space,
                           max_episode_steps: int | None = None) -> ResourceEstimate:
        """What a job would need, checked against the limits before it is accepted. The default counts the
        MLPs ``hidden_sizes`` describes (two networks: actor and critic, or Q and target) with their Adam
        moments, and the copies a checkpoint write makes; agents with buffers or rollouts add them."""
        parameters = cls.network_parameters(hp, observation_space, action_space)
        checkpoint = 4 * parameters * 2  # float32 weights of both networks, and Adam's two moments of one
        return ResourceEstimate(memory_bytes=WORKER_BASELINE_BYTES + CHECKPOINT_COPIES * checkpoint,
                                parameters=parameters, checkpoint_bytes=checkpoint)

    @classmethod
    def network_parameters(cls, hp: HyperparameterModel, observation_space: gym.Space,
                           action_space: gym.Space) -> int:
        """Parameters of the two MLPs ``hidden_sizes`` describes; 0 for an agent without one."""
        from rltrain_service.agents.common import flat_obs_dim

        hidden = list(getattr(hp, "hidden_sizes", []) or [])
        if not hidden:
            return 0
        n_out = int(np.prod(action_space.shape)) if action_space.shape else int(getattr(action_space, "n", 1))
        widths = [flat_obs_dim(observation_space), *hidden, n_out]
        return 2 * sum((a + 1) * b for a, b in zip(widths, widths[1:], strict=False))

    @abstractmethod
    def learn(self, ctx: TrainingContext) -> None:
        """Train until ``ctx.done``."""

    @abstractmethod
    def predict(self, observations: np.ndarray) -> np.ndarray:
        """Greedy (deterministic) actions for a batch of raw observations."""

    @abstractmethod
    def policy_tensors(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The portable policy: its tensors and the JSON spec the SDK's ``Policy`` acts from."""

    @abstractmethod
    def load_policy_tensors(self, tensors: dict[str, np.ndarray]) -> None:
        """Restore what ``policy_tensors`` saved."""

    def training_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Everything beyond the policy that resuming needs (optimizer, buffers, RNG), as tensors + JSON.

        Names of tensors start with ``state.``. The default holds the random generators and, when the agent
        has one, ``self.optimizer``.
        """
        from rltrain_service.agents.state import optimizer_state, rng_state

        tensors, rng_meta = rng_state(self.rng, self.torch_generator, self.device)
        meta: dict[str, Any] = {"rng": rng_meta}
        optimizer = getattr(self, "optimizer", None)
        if optimizer is not None:
            opt_tensors, meta["optimizer"] = optimizer_state("optimizer", optimizer)
            tensors.update(opt_tensors)
        return {f"state.{k}": v for k, v in tensors.items()}, meta

    def load_training_state(self, tensors: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        from rltrain_service.agents.state import load_optimizer_state, load_rng_state

        own = {k.removeprefix("state."): v for k, v in tensors.items() if k.startswith("state.")}
        load_rng_state(self.rng, own, meta["rng"], self.torch_generator, self.device)
        if "optimizer" in meta:
            load_optimizer_state("optimizer", getattr(self, "optimizer"), own, meta["optimizer"])  # noqa: B009


class TrainingContext:
    """Counts steps and episodes, runs evaluations and checkpoints when due, and says when to stop."""

    _POLL_SECONDS = 0.05

    def __init__(self, config: JobSpec, hooks: TrainingHooks, make_env: Callable[[], gym.Env],
                 evaluate: Callable[[], tuple[float, float, float]],
                 save_checkpoint: Callable[[str, float | None], None]):
        self.config = config
        self.hooks = hooks
        self.make_env = make_env
        self._evaluate = evaluate
        self._save_checkpoint = save_checkpoint
        self.timesteps = 0
        self.episodes = 0
        self.recent_returns: deque[float] = deque(maxlen=100)
        self.last_eval_return: float | None = None
        self.best_eval_return: float | None = None
        self.solved = False
        self.stop_requested = False
        self._next_eval = config.eval.every_timesteps or 0
        self._next_checkpoint = config.checkpoint.every_timesteps or 0
        self._last_poll = time.monotonic()
        self._restart_checkpoint_clock()
        self._sps_mark = (time.monotonic(), 0)
        self._evaluated_at = -1
        self.eval_seconds = 0.0  # wall time spent evaluating, so benchmarks can take it off the clock
        #: Packed seeds: periodic evaluations wait in ``pending_evaluation`` (timestep, episode) until the
        #: trainer runs them, all the seeds' together, before the next update.
        self.defer_evaluations = False
        self.pending_evaluation: tuple[int, int] | None = None

    def env_seed(self, seed: int) -> int:
        """The seed for an agent's first env reset: the job's seed, moved on when resuming."""
        return seed + self.timesteps

    def state(self) -> dict[str, Any]:
        """The counters a resumed run continues from (JSON)."""
        return {
            "timesteps": self.timesteps, "episodes": self.episodes, "recent_returns": list(self.recent_returns),
            "last_eval_return": self.last_eval_return, "best_eval_return": self.best_eval_return,
            "next_eval": self._next_eval, "next_checkpoint": self._next_checkpoint,
        }

    def restore(self, state: dict[str, Any]) -> None:
        self.timesteps = int(state["timesteps"])
        self.episodes = int(state["episodes"])
        self.recent_returns.extend(float(r) for r in state["recent_returns"])
        self.last_eval_return = state["last_eval_return"]
        self.best_eval_return = state["best_eval_return"]
        self._next_eval = int(state["next_eval"])
        self._next_checkpoint = int(state["next_checkpoint"])
        self._evaluated_at = self.timesteps
        self._sps_mark = (time.monotonic(), self.timesteps)
        self._restart_checkpoint_clock()

    def _restart_checkpoint_clock(self) -> None:
        """The next time-based periodic checkpoint falls due ``checkpoint_every_seconds`` from now."""
        self._checkpoint_due_at = time.monotonic() + (self.config.checkpoint.every_seconds or 0.0)

    @property
    def budget_used(self) -> float:
        """The fraction of the job's budget spent so far, in [0, 1]."""
        c = self.config
        used = 0.0
        if c.total_timesteps:
            used = max(used, self.timesteps / c.total_timesteps)
        if c.total_episodes:
            used = max(used, self.episodes / c.total_episodes)
        return min(used, 1.0)

    @property
    def done(self) -> bool:
        return self.stop_requested or self.solved or self.budget_used >= 1.0

    @property
    def stopping(self) -> bool:
        """No more updates: a stop was asked for, or an evaluation reached ``stop_on_eval_return``. An
        agent checks it between collecting and learning, so a solved run ends with the policy that solved
        it (what its ``final`` checkpoint holds and its last evaluation scored); a spent budget still
        learns from the steps it collected."""
        return self.stop_requested or self.solved

    def step(self, n: int = 1) -> None:
        """Record ``n`` environment steps; evaluate, checkpoint and poll for a stop when due."""
        self.timesteps += n
        eval_every, checkpoint = self.config.eval.every_timesteps, self.config.checkpoint
        if eval_every and self.timesteps >= self._next_eval:
            while self._next_eval <= self.timesteps:
                self._next_eval += eval_every
            if self.defer_evaluations:
                # The policy does not change until the next update: evaluating it later gives the same
                # numbers, recorded at this timestep.
                self._evaluated_at = self.timesteps
                self.pending_evaluation = (self.timesteps, self.episodes)
            else:
                self.evaluate()
        now = time.monotonic()
        checkpoint_due = checkpoint.every_seconds is not None and now >= self._checkpoint_due_at
        if checkpoint.every_timesteps and self.timesteps >= self._next_checkpoint:
            while self._next_checkpoint <= self.timesteps:
                self._next_checkpoint += checkpoint.every_timesteps
            checkpoint_due = True
        if checkpoint_due:
            self._save_checkpoint("periodic", None)
            self._restart_checkpoint_clock()
            now = time.monotonic()
        if now - self._last_poll >= self._POLL_SECONDS:
            self._last_poll = now
            self.hooks.progress(self.timesteps, self.episodes)
            if self.hooks.should_stop():
                self.stop_requested = True

    def episode_done(self, episode_return: float, length: int, **values: float) -> None:
        """Record one finished training episode and its metrics."""
        self.episodes += 1
        self.recent_returns.append(float(episode_return))
        self.hooks.metric("episode", self.timesteps, self.episodes,
                          {"return": float(episode_return), "length": float(length), **values})

    def log_train(self, **values: float) -> None:
        """Record periodic training statistics; steps per second is added here."""
        now = time.monotonic()
        mark_time, mark_steps = self._sps_mark
        if now > mark_time:
            values["steps_per_second"] = (self.timesteps - mark_steps) / (now - mark_time)
        self._sps_mark = (now, self.timesteps)
        self.hooks.metric("train", self.timesteps, self.episodes, {k: float(v) for k, v in values.items()})

    def evaluate(self) -> None:
        """Evaluate the greedy policy now; a new best is checkpointed as ``best``. With
        ``defer_evaluations`` (packed seeds), a periodic evaluation that falls due is left pending for the
        trainer to run with the others' (``pending_evaluation``, ``record_evaluation``)."""
        if self._evaluated_at == self.timesteps:
            return
        self._evaluated_at = self.timesteps
        started = time.perf_counter()
        mean, std, length = self._evaluate()
        self.record_evaluation_now(mean, std, length, time.perf_counter() - started)

    @property
    def final_evaluation_due(self) -> bool:
        """Whether the run's end (``TrainingRun.finish``) evaluates it once more: it was not stopped, it
        evaluates periodically, it is not solved (a solved run stopped learning at the evaluation that
        solved it, and the same policy gives the same numbers), and it has not been evaluated at this
        timestep yet."""
        return (not self.stop_requested and bool(self.config.eval.every_timesteps) and not self.solved
                and self._evaluated_at != self.timesteps)

    def record_evaluation_now(self, mean: float, std: float, length: float, duration: float) -> None:
        """An evaluation of the current policy (``evaluate``'s, or one that ran elsewhere: a pack's, of
        several seeds at once): recorded at this timestep, which is not evaluated again."""
        self._evaluated_at = self.timesteps
        self.record_evaluation(mean, std, length, duration, self.timesteps, self.episodes)

    def record_evaluation(self, mean: float, std: float, length: float, duration: float, timestep: int,
                          episode: int) -> None:
        """The outcome of an evaluation of the policy as it was at ``timestep``: its metric, a ``best``
        checkpoint when it is the best yet, and the stop when it reaches ``stop_on_eval_return``."""
        self.eval_seconds += duration
        self.last_eval_return = mean
        self.hooks.metric("eval", timestep, episode,
                          {"eval_return_mean": mean, "eval_return_std": std, "eval_length_mean": length,
                           "eval_seconds": duration})
        if self.best_eval_return is None or mean > self.best_eval_return:
            self.best_eval_return = mean
            self._save_checkpoint("best", mean)
        target = self.config.stop_on_eval_return
        if target is not None and mean >= target:
            self.solved = True

    def result(self) -> TrainingResult:
        c = self.config
        threshold = c.stop_on_eval_return if c.stop_on_eval_return is not None else c.solved_return
        solved = threshold is not None and self.best_eval_return is not None and self.best_eval_return >= threshold
        return TrainingResult(
            timesteps=self.timesteps,
            episodes=self.episodes,
            last_eval_return=self.last_eval_return,
            best_eval_return=self.best_eval_return,
            solved=solved,
            mean_return_last_100=float(np.mean(self.recent_returns)) if self.recent_returns else None,
            stopped=self.stop_requested,
        )
