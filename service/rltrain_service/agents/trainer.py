"""One training run from a ``JobSpec``: build the environments and the agent, learn, evaluate,
checkpoint. The worker calls ``run_training`` with its hooks; tests call it with in-memory hooks."""

from __future__ import annotations

import platform
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from rltrain_service import __version__
from rltrain_service.agents.base import Agent, TrainingContext, TrainingHooks, TrainingResult
from rltrain_service.agents.common import evaluate_policy
from rltrain_service.agents.device import resolve_device
from rltrain_service.agents.registry import get_agent_class
from rltrain_service.envs.catalog import get_env_entry, make_vec_env
from rltrain_service.jobs.manifest import job_manifest
from rltrain_service.spec import JobSpec

# Evaluation starts from its own seeds, far from the training env's, so the two never share episodes.
EVAL_SEED_OFFSET = 1_000_003


def library_versions() -> dict[str, str]:
    return {
        "rltrain": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
    }


def runtime(device: torch.device | str = "cpu") -> dict[str, Any]:
    """What this process trains with: the part of a job's manifest that its spec does not hold."""
    return {"versions": library_versions(), "device": str(device)}


def seed_everything(seed: int) -> None:
    """Seed the global generators that torch and numpy code may reach for."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def job_device(config: JobSpec) -> torch.device:
    """Where this worker trains the job (``agents/device.py``); DeviceUnavailable if it cannot."""
    return resolve_device(config.device, config.resources.num_gpus)


def build_agent(config: JobSpec, device: torch.device | None = None) -> Agent:
    """The agent a spec describes, freshly initialised from its seed, on ``device`` (the job's own
    ``job_device`` when not given)."""
    cls = get_agent_class(config.agent)
    entry = get_env_entry(config.env)
    env = entry.make(config.env_kwargs)
    try:
        hp = cls.Hyperparameters.model_validate(config.hyperparameters)
        agent = cls(env.observation_space, env.action_space, hp, config.seed)
    finally:
        env.close()
    return agent.to(device if device is not None else job_device(config))


def checkpoint_metadata(config: JobSpec, policy_spec: dict[str, Any], timestep: int, episode: int, kind: str,
                        eval_return: float | None, device: torch.device | str = "cpu") -> dict[str, Any]:
    return {
        "agent": config.agent,
        "env": config.env,
        "env_kwargs": config.env_kwargs,
        "hyperparameters": config.hyperparameters,
        "seed": config.seed,
        "timestep": timestep,
        "episode": episode,
        "kind": kind,
        "eval_return": eval_return,
        "policy": policy_spec,
        "versions": library_versions(),
        "manifest": job_manifest(config.model_dump(mode="json"), runtime(device)),
    }


class TrainingRun:
    """One job's training, set up: its agent (fresh from the seed, or restored from ``resume``), its
    evaluation envs and its ``TrainingContext``. An agent's ``learn`` trains it; ``finish`` ends it.

    ``resume`` is a checkpoint's (tensors, metadata): the run continues from its weights, optimizer,
    buffers, random generators and counters. The episode that was in progress starts over.
    """

    def __init__(self, config: JobSpec, hooks: TrainingHooks,
                 resume: tuple[dict[str, np.ndarray], dict[str, Any]] | None = None):
        seed_everything(config.seed)
        self.config, self.hooks = config, hooks
        entry = get_env_entry(config.env)
        self.agent = agent = build_agent(config)
        self.eval_envs = make_vec_env(config.env, config.env_kwargs, config.eval.episodes)
        self.ctx = TrainingContext(config, hooks, lambda: entry.make(config.env_kwargs), self._evaluate, self._save)
        if resume is not None:
            tensors, metadata = resume
            agent.load_policy_tensors(tensors)
            agent.load_training_state(tensors, metadata["state"])
            self.ctx.restore(metadata["context"])

    def _evaluate(self) -> tuple[float, float, float]:
        return evaluate_policy(self.agent.predict, self.eval_envs, self.config.seed + EVAL_SEED_OFFSET)

    def _save(self, kind: str, eval_return: float | None) -> None:
        agent, ctx = self.agent, self.ctx
        tensors, spec = agent.policy_tensors()
        state_tensors, state = agent.training_state()
        tensors.update(state_tensors)
        metadata = checkpoint_metadata(self.config, spec, ctx.timesteps, ctx.episodes, kind, eval_return,
                                       agent.device)
        metadata.update(state=state, context=ctx.state())
        self.hooks.checkpoint(kind, ctx.timesteps, ctx.episodes, eval_return, tensors, metadata)

    def finish(self) -> TrainingResult:
        """After learning: a stopped run saves a resumable checkpoint when its hooks ask for one; a run
        that was not stopped is evaluated once more and saves its ``final`` checkpoint. A solved run is
        not evaluated again: it stopped learning at the evaluation that solved it (``ctx.stopping``), and
        an evaluation of the same policy gives the same numbers (its envs restart from the same seed)."""
        ctx = self.ctx
        if ctx.stop_requested and self.hooks.checkpoint_before_stop():
            self._save("periodic", None)
        if not ctx.stop_requested:
            if ctx.final_evaluation_due:
                ctx.evaluate()
            self._save("final", ctx.last_eval_return)
        self.hooks.progress(ctx.timesteps, ctx.episodes)
        return ctx.result()

    def close(self) -> None:
        self.eval_envs.close()


def run_training(config: JobSpec, hooks: TrainingHooks,
                 resume: tuple[dict[str, np.ndarray], dict[str, Any]] | None = None) -> TrainingResult:
    """Train to the end of the budget, a solved evaluation, or a stop request; return the outcome."""
    run = TrainingRun(config, hooks, resume)
    try:
        run.agent.learn(run.ctx)
        return run.finish()
    finally:
        run.close()


#: More runs for a pack with room: (spec, hooks, resume point) of each, as ``run_packed_training`` takes.
MoreRuns = Callable[[int], list[tuple[JobSpec, TrainingHooks, tuple[dict[str, np.ndarray], dict[str, Any]] | None]]]


def run_packed_training(configs: list[JobSpec], hooks: list[TrainingHooks],
                        resumes: list[tuple[dict[str, np.ndarray], dict[str, Any]] | None],
                        on_finished: Callable[[int, TrainingResult], None], more: MoreRuns | None = None) -> None:
    """Train several seeds of one PPO spec packed into one batched model (``agents/packed.py``), each
    with its own hooks and resume point as ``run_training`` would; ``on_finished(i, result)`` is called
    as each seed's run ends, while the others go on (i: its position in ``configs``, then in the order
    ``more`` gave further runs). ``more(n)``, asked when n seeds have left the pack, may give up to n
    more runs to take their places."""
    from rltrain_service.agents.packed import Evaluation, learn_packed, take_global_generator, unpackable_reason
    from rltrain_service.agents.ppo import PPO

    runs: list[TrainingRun] = []

    def set_up(config: JobSpec, run_hooks: TrainingHooks,
               resume: tuple[dict[str, np.ndarray], dict[str, Any]] | None) -> tuple[PPO, TrainingContext, Evaluation]:
        run = TrainingRun(config, run_hooks, resume)
        runs.append(run)
        if not isinstance(run.agent, PPO):
            raise ValueError(unpackable_reason(config.agent))
        if run.agent.device.type != "cpu":
            raise ValueError(f"packed seeds train on the CPU, not on {run.agent.device}")
        take_global_generator(run.agent)
        return run.agent, run.ctx, Evaluation(run.eval_envs, config.seed + EVAL_SEED_OFFSET)

    def done(i: int) -> None:
        on_finished(i, runs[i].finish())

    def refill(n: int) -> list[tuple[PPO, TrainingContext, Evaluation]]:
        return [set_up(*given) for given in (more(n) if more is not None else [])]

    try:
        first = [set_up(*given) for given in zip(configs, hooks, resumes, strict=True)]
        learn_packed([a for a, _, _ in first], [c for _, c, _ in first], [e for _, _, e in first], done,
                     refill if more is not None else None)
    finally:
        for run in runs:
            run.close()
