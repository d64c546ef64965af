"""Resolve a submitted job: validate it against the catalogues and limits, fill in every default.

Nothing here trusts the request: the environment id must be on the allow-list, its kwargs pass its
model, the agent must exist and handle the env's spaces, and every hyperparameter is typed, bounded
and known (a misspelt key gets a "did you mean").
"""

from __future__ import annotations

import difflib
import secrets
from typing import Any

from pydantic import ValidationError

from rltrain_service.agents.base import WORKER_BASELINE_BYTES, Agent, ResourceEstimate
from rltrain_service.agents.common import Hyperparameters
from rltrain_service.agents.registry import UnknownAgent, get_agent_class
from rltrain_service.db.engine import max_blob_bytes
from rltrain_service.envs.catalog import UnknownEnvironment, env_spaces, get_env_entry
from rltrain_service.errors import ValidationFailed, describe_pydantic_errors
from rltrain_service.settings import Settings
from rltrain_service.spec import JobCreate, JobSpec


def resolve_hyperparameters(cls: type[Agent], env_id: str, given: dict[str, Any],
                            observation_space: Any) -> Hyperparameters:
    """Tuned env defaults under the user's values, validated; raises ValidationFailed naming the field."""
    fields = cls.Hyperparameters.model_fields
    for key in given:
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.6)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ValidationFailed.at(["hyperparameters", key],
                                      f"unknown hyperparameter '{key}' for agent '{cls.name}'{hint}")
    merged = {**cls.env_defaults.get(env_id, {}), **given}
    try:
        hp = cls.Hyperparameters.model_validate(merged)
    except ValidationError as exc:
        raise describe_pydantic_errors(exc.errors(), ["hyperparameters"]) from None
    try:
        cls.check_hyperparameters(hp, observation_space)
    except ValueError as exc:
        field, _, message = str(exc).partition(": ")
        raise ValidationFailed.at(["hyperparameters", field], message or str(exc)) from None
    return hp


#: An evaluation may take at most this many times the env steps trained between evaluations (counting
#: each evaluation episode at the env's step limit).
MAX_EVAL_COST_RATIO = 10
#: Periodic checkpoints may write at most this much per env step trained, and per second of training.
MAX_CHECKPOINT_BYTES_PER_STEP = 64 * 2**10
MAX_CHECKPOINT_BYTES_PER_SECOND = 16 * 2**20


def gib(n: float) -> str:
    return f"{n / 2**30:,.2f} GiB" if n >= 2**30 else f"{n / 2**20:,.0f} MiB"


def _check_resources(spec: JobCreate, estimate: ResourceEstimate, settings: Settings,
                     max_episode_steps: int | None) -> None:
    """Refuse what would exhaust the worker's memory, never fit in the database, or spend more on
    evaluations and checkpoints than on training; each refusal names the field to change."""
    if estimate.parameters > settings.max_network_parameters:
        raise ValidationFailed.at(["hyperparameters", "hidden_sizes"],
                                  f"the networks would have about {estimate.parameters:,} parameters; the limit is "
                                  f"{settings.max_network_parameters:,}")
    if estimate.memory_bytes > settings.max_job_memory_bytes:
        raise ValidationFailed.at(["hyperparameters", estimate.memory_field],
                                  f"{estimate.memory_what} would need about {gib(estimate.memory_bytes)} in the "
                                  f"worker (its {gib(WORKER_BASELINE_BYTES)} baseline included); the limit is "
                                  f"{gib(settings.max_job_memory_bytes)} (max_job_memory_bytes)")
    # The URL's backend is all that counts: the default (SQLite in the data dir) need not be resolved on disk.
    checkpoint_limit = min(settings.max_checkpoint_bytes, max_blob_bytes(settings.database_url or "sqlite://"))
    if estimate.checkpoint_bytes > checkpoint_limit:
        raise ValidationFailed.at(["hyperparameters", estimate.checkpoint_field],
                                  f"a checkpoint would be about {gib(estimate.checkpoint_bytes)}; the database takes "
                                  f"at most {gib(checkpoint_limit)} per checkpoint")
    if spec.eval.every_timesteps is not None and max_episode_steps:
        worst = spec.eval.episodes * max_episode_steps
        if worst > MAX_EVAL_COST_RATIO * spec.eval.every_timesteps:
            least = -(-worst // MAX_EVAL_COST_RATIO)
            raise ValidationFailed.at(["eval", "every_timesteps"],
                                      f"an evaluation of {spec.eval.episodes} episodes may take {worst:,} steps, more "
                                      f"than {MAX_EVAL_COST_RATIO}x the {spec.eval.every_timesteps:,} trained between "
                                      f"evaluations; evaluate every {least:,} steps or more, or fewer episodes")
    every_steps, every_seconds = spec.checkpoint.every_timesteps, spec.checkpoint.every_seconds
    if every_steps is not None and estimate.checkpoint_bytes > MAX_CHECKPOINT_BYTES_PER_STEP * every_steps:
        least = -(-estimate.checkpoint_bytes // MAX_CHECKPOINT_BYTES_PER_STEP)
        raise ValidationFailed.at(["checkpoint", "every_timesteps"],
                                  f"a checkpoint of about {gib(estimate.checkpoint_bytes)} every {every_steps:,} "
                                  f"steps writes more than {MAX_CHECKPOINT_BYTES_PER_STEP // 1024} KiB per step; "
                                  f"checkpoint every {least:,} steps or more")
    if every_seconds is not None and estimate.checkpoint_bytes > MAX_CHECKPOINT_BYTES_PER_SECOND * every_seconds:
        seconds = estimate.checkpoint_bytes / MAX_CHECKPOINT_BYTES_PER_SECOND
        raise ValidationFailed.at(["checkpoint", "every_seconds"],
                                  f"a checkpoint of about {gib(estimate.checkpoint_bytes)} every {every_seconds} s "
                                  f"writes more than {MAX_CHECKPOINT_BYTES_PER_SECOND // 2**20} MiB per second; "
                                  f"checkpoint every {seconds:.1f} s or more")


def _check_memory_request(spec: JobCreate, estimate: ResourceEstimate) -> None:
    """A job may ask for more memory than its estimate, never less. (Null stays null in the spec: the
    estimate of whatever the spec is, so that a clone with larger networks asks for more by itself.)"""
    memory = spec.resources.memory
    if memory is not None and memory < estimate.memory_bytes:
        raise ValidationFailed.at(["resources", "memory"],
                                  f"{gib(memory)} is less than the job needs: about {gib(estimate.memory_bytes)} "
                                  f"({estimate.memory_what} and the worker's baseline); ask for at least "
                                  f"{estimate.memory_bytes} bytes, or leave it null")


def estimate_job(spec: JobSpec) -> ResourceEstimate:
    """The resources a resolved job needs (what submission checked, and its worker's memory limit)."""
    cls = get_agent_class(spec.agent)
    observation_space, action_space = env_spaces(spec.env, spec.env_kwargs)
    hp = cls.Hyperparameters.model_validate(spec.hyperparameters)
    return cls.estimate_resources(hp, observation_space, action_space, spec.env_kwargs.get("max_episode_steps"))


def resolve_job(spec: JobCreate, settings: Settings) -> JobSpec:
    """Check a JobCreate against catalogues and limits; return the spec to store, or raise ValidationFailed."""
    try:
        entry = get_env_entry(spec.env)
    except UnknownEnvironment as exc:
        raise ValidationFailed.at(["env"], str(exc)) from None
    try:
        env_kwargs = entry.kwargs_model.model_validate(spec.env_kwargs).model_dump(mode="json")
    except ValidationError as exc:
        raise describe_pydantic_errors(exc.errors(), ["env_kwargs"]) from None
    try:
        cls = get_agent_class(spec.agent)
    except UnknownAgent as exc:
        raise ValidationFailed.at(["agent"], str(exc)) from None
    observation_space, action_space = env_spaces(spec.env, env_kwargs)
    reason = cls.unsupported_reason(observation_space, action_space)
    if reason:
        raise ValidationFailed.at(["agent"], f"{reason} ({spec.env} has {type(observation_space).__name__} "
                                             f"observations and {type(action_space).__name__} actions)")
    hyperparameters = resolve_hyperparameters(cls, spec.env, spec.hyperparameters, observation_space)
    max_episode_steps = env_kwargs.get("max_episode_steps")
    estimate = cls.estimate_resources(hyperparameters, observation_space, action_space, max_episode_steps)
    _check_resources(spec, estimate, settings, max_episode_steps)
    if spec.eval.episodes > settings.max_eval_episodes:
        raise ValidationFailed.at(["eval", "episodes"], f"at most {settings.max_eval_episodes}")

    if spec.total_timesteps is None and spec.total_episodes is None:
        raise ValidationFailed.at(["total_timesteps"], "give total_timesteps or total_episodes (or both)")
    if spec.total_timesteps is not None and spec.total_timesteps > settings.max_total_timesteps:
        raise ValidationFailed.at(["total_timesteps"], f"at most {settings.max_total_timesteps}")
    if spec.total_episodes is not None and spec.total_episodes > settings.max_total_episodes:
        raise ValidationFailed.at(["total_episodes"], f"at most {settings.max_total_episodes}")
    texts: list[tuple[list[str | int], str | None]] = [(["name"], spec.name)]
    texts += [(["tags", i], tag) for i, tag in enumerate(spec.tags)]
    for loc, value in texts:
        if value is not None and (len(value) > 200 or any(ord(ch) < 32 for ch in value)):
            raise ValidationFailed.at(loc, "at most 200 printable characters")

    _check_memory_request(spec, estimate)
    if spec.device.startswith("cuda") and not spec.resources.num_gpus:
        raise ValidationFailed.at(["device"], f"'{spec.device}' needs a GPU: set resources.num_gpus (1, or a fraction "
                                              "to share one), so that the job is placed where there is one")

    seed = spec.seed if spec.seed is not None else secrets.randbelow(2**31)
    return JobSpec.model_validate({**dict(spec), "env_kwargs": env_kwargs, "seed": seed,
                                   "hyperparameters": hyperparameters.model_dump(mode="json"),
                                   "solved_return": entry.solved_return})
