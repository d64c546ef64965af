"""One training run from a ``JobSpec``: build the environments and the agent, learn, evaluate,
checkpoint. The worker calls ``run_training`` with its hooks; tests call it with in-memory hooks."""

from __future__ import annotations

import platform
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from rltrain_service import __version__
from rltrain_service.agents.base import Agent, TrainingContext, TrainingHooks, TrainingResult
from rltrain_service.agents.common import evaluate_policy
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


#: Where jobs train: CPU only until GPU placement comes (a job's manifest records it).
DEVICE = "cpu"


def runtime() -> dict[str, Any]:
    """What this process trains with: the part of a job's manifest that its spec does not hold."""
    return {"versions": library_versions(), "device": DEVICE}


def seed_everything(seed: int) -> None:
    """Seed the global generators that torch and numpy code may reach for."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def build_agent(config: JobSpec) -> Agent:
    """The agent a spec describes, freshly initialised from its seed."""
    cls = get_agent_class(config.agent)
    entry = get_env_entry(config.env)
    env = entry.make(config.env_kwargs)
    try:
        hp = cls.Hyperparameters.model_validate(config.hyperparameters)
        return cls(env.observation_space, env.action_space, hp, config.seed)
    finally:
        env.close()


def checkpoint_metadata(config: JobSpec, policy_spec: dict[str, Any],
                        timestep: int, episode: int, kind: str, eval_return: float | None) -> dict[str, Any]:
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
        "manifest": job_manifest(config.model_dump(mode="json"), runtime()),
    }


def run_training(config: JobSpec, hooks: TrainingHooks,
                 resume: tuple[dict[str, np.ndarray], dict[str, Any]] | None = None) -> TrainingResult:
    """Train to the end of the budget, a solved evaluation, or a stop request; return the outcome.

    ``resume`` is a checkpoint's (tensors, metadata): the run continues from its weights, optimizer,
    buffers, random generators and counters. The episode that was in progress starts over.
    """
    seed_everything(config.seed)
    entry = get_env_entry(config.env)
    agent = build_agent(config)
    eval_envs = make_vec_env(config.env, config.env_kwargs, config.eval.episodes)
    ctx: TrainingContext

    def evaluate() -> tuple[float, float, float]:
        return evaluate_policy(agent.predict, eval_envs, config.seed + EVAL_SEED_OFFSET)

    def save(kind: str, eval_return: float | None) -> None:
        tensors, spec = agent.policy_tensors()
        state_tensors, state = agent.training_state()
        tensors.update(state_tensors)
        metadata = checkpoint_metadata(config, spec, ctx.timesteps, ctx.episodes, kind, eval_return)
        metadata.update(state=state, context=ctx.state())
        hooks.checkpoint(kind, ctx.timesteps, ctx.episodes, eval_return, tensors, metadata)

    ctx = TrainingContext(config, hooks, lambda: entry.make(config.env_kwargs), evaluate, save)
    if resume is not None:
        tensors, metadata = resume
        agent.load_policy_tensors(tensors)
        agent.load_training_state(tensors, metadata["state"])
        ctx.restore(metadata["context"])
    try:
        agent.learn(ctx)
        if ctx.stop_requested and hooks.checkpoint_before_stop():
            save("periodic", None)
        if not ctx.stop_requested:
            if config.eval.every_timesteps:
                ctx.evaluate()
            save("final", ctx.last_eval_return)
    finally:
        eval_envs.close()
    hooks.progress(ctx.timesteps, ctx.episodes)
    return ctx.result()
