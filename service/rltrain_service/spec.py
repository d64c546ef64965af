"""A job's options, in one model.

``JobOptions`` is every option a user chooses. ``JobCreate`` (the body of ``POST /jobs``) is those
options with an optional seed; ``JobSpec`` is the same options once resolved (``jobs/resolve.py``): every
default filled in, the seed chosen, hyperparameters merged over the agent's tuned per-env defaults and
validated, and the env's "solved" threshold recorded. The spec is frozen, stored as it is (the
``jobs.spec`` column), trained from directly by the worker, and embedded in ``JobPublic``.

Adding a job option is one field here (plus a migration when the queue must query it as a column).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class EvalConfig(StrictModel):
    every_timesteps: int | None = Field(
        5000, ge=1, le=100_000_000, description="Evaluate every this many env steps; null: only at the end."
    )
    episodes: int = Field(10, ge=1, le=1000, description="Episodes per evaluation.")


class CheckpointConfig(StrictModel):
    """When periodic (resumable) checkpoints are saved: every ``every_seconds`` of training, and/or every
    ``every_timesteps`` env steps, whichever falls due first. They bound what a crashed worker loses;
    a shutdown or pause saves one anyway."""

    every_timesteps: int | None = Field(
        None, ge=1, le=100_000_000,
        description="Save a periodic (resumable) checkpoint every this many env steps; null: not by steps.",
    )
    every_seconds: float | None = Field(
        30.0, ge=0.1, le=86_400.0,
        description="Save a periodic checkpoint every this many seconds of training; null: not by time.",
    )
    keep_last: int = Field(3, ge=1, le=100, description="Periodic checkpoints kept (best and final always are).")


class JobOptions(StrictModel):
    """Every option of a training job. ``hyperparameters`` and ``env_kwargs`` are validated per agent and env."""

    agent: str = Field(..., max_length=64, description="The agent; see GET /agents.")
    env: str = Field(..., max_length=64, description="An environment id; see GET /envs.")
    env_kwargs: dict[str, Any] = Field(default_factory=dict, description="Validated per env; see GET /envs.")
    hyperparameters: dict[str, Any] = Field(
        default_factory=dict, description="Validated per agent; unknown keys are rejected; defaults filled in."
    )
    total_timesteps: int | None = Field(None, ge=1, description="Stop after this many env steps.")
    total_episodes: int | None = Field(None, ge=1, description="Stop after this many episodes.")
    eval: EvalConfig = Field(default_factory=EvalConfig)
    stop_on_eval_return: float | None = Field(
        None, ge=-1e9, le=1e9, description="Finish early, solved, once an evaluation's mean reaches this."
    )
    checkpoint: CheckpointConfig = Field(default_factory=CheckpointConfig)
    name: str | None = Field(None, max_length=200)
    tags: list[str] = Field(default_factory=list, max_length=20)
    priority: int = Field(0, ge=-1000, le=1000, description="Higher runs first; ties in submission order.")
    time_limit_seconds: float | None = Field(
        None, gt=0, le=30 * 86400, description="Fail the job (code timeout) after this much training time."
    )


class JobCreate(JobOptions):
    """A training job to run (the body of ``POST /jobs``)."""

    seed: int | None = Field(None, ge=0, le=2**32 - 1, description="When absent the server picks one.")


class JobSpec(JobOptions):
    """A job's options resolved: what is stored, what the worker trains from, what ``JobPublic`` shows."""

    model_config = ConfigDict(frozen=True)

    seed: int = Field(..., ge=0, le=2**32 - 1)
    solved_return: float | None = Field(
        None, description="The env's 'solved' threshold (CartPole-v1: 475), used when stop_on_eval_return is null."
    )
