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

from rltrain_service.agents.base import Agent
from rltrain_service.agents.common import Hyperparameters
from rltrain_service.agents.registry import UnknownAgent, get_agent_class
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
    memory, parameters = cls.estimate_resources(hyperparameters, observation_space, action_space)
    if memory > settings.max_replay_buffer_bytes:
        raise ValidationFailed.at(["hyperparameters", "buffer_size"],
                                  f"the replay buffer would need about {memory / 2**20:,.0f} MiB; the limit is "
                                  f"{settings.max_replay_buffer_bytes / 2**20:,.0f} MiB")
    if parameters > settings.max_network_parameters:
        raise ValidationFailed.at(["hyperparameters", "hidden_sizes"],
                                  f"the networks would have about {parameters:,} parameters; the limit is "
                                  f"{settings.max_network_parameters:,}")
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

    seed = spec.seed if spec.seed is not None else secrets.randbelow(2**31)
    return JobSpec.model_validate({**dict(spec), "env_kwargs": env_kwargs, "seed": seed,
                                   "hyperparameters": hyperparameters.model_dump(mode="json"),
                                   "solved_return": entry.solved_return})
