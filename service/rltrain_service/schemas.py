"""The API's request and response models (apart from the SQLAlchemy models)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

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


class JobCreate(StrictModel):
    """A training job to run. ``hyperparameters`` and ``env_kwargs`` are validated per agent and env."""

    agent: str = Field(..., max_length=64, description="q_learning | dqn | ...; see GET /agents.")
    env: str = Field(..., max_length=64, description="An environment id from GET /envs.")
    env_kwargs: dict[str, Any] = Field(default_factory=dict)
    hyperparameters: dict[str, Any] = Field(default_factory=dict)
    total_timesteps: int | None = Field(None, ge=1, description="Stop after this many env steps.")
    total_episodes: int | None = Field(None, ge=1, description="Stop after this many episodes.")
    seed: int | None = Field(None, ge=0, le=2**32 - 1, description="When absent the server picks one.")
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


class ErrorInfo(BaseModel):
    code: str
    message: str


class Progress(BaseModel):
    timesteps: int
    episodes: int
    fraction: float
    steps_per_second: float | None
    eta_seconds: float | None


class Result(BaseModel):
    last_eval_return: float | None
    best_eval_return: float | None
    solved: bool
    mean_return_last_100: float | None


class JobPublic(BaseModel):
    id: str
    status: Literal["queued", "running", "paused", "succeeded", "failed", "cancelled"]
    agent: str
    env: str
    env_kwargs: dict[str, Any]
    hyperparameters: dict[str, Any]
    seed: int
    total_timesteps: int | None
    total_episodes: int | None
    eval: EvalConfig
    stop_on_eval_return: float | None
    checkpoint: CheckpointConfig
    name: str | None
    tags: list[str]
    priority: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int
    cancel_requested: bool
    pause_requested: bool
    time_limit_seconds: float | None
    running_seconds: float
    progress: Progress
    result: Result
    error: ErrorInfo | None


class JobsPublic(BaseModel):
    data: list[JobPublic]
    next_cursor: str | None


class MetricPublic(BaseModel):
    seq: int
    kind: Literal["episode", "train", "eval"]
    timestep: int
    episode: int
    values: dict[str, float]
    time: datetime


class MetricsPublic(BaseModel):
    data: list[MetricPublic]
    next_after: int | None


class CheckpointPublic(BaseModel):
    id: str
    timestep: int
    episode: int
    kind: Literal["periodic", "best", "final"]
    eval_return: float | None
    sha256: str
    size_bytes: int
    created_at: datetime


class CheckpointsPublic(BaseModel):
    data: list[CheckpointPublic]


class PredictRequest(StrictModel):
    observations: list[Any] = Field(..., min_length=1, description="Raw observations, as the env emits them.")
    checkpoint: str = Field("best", max_length=40, description="best | latest | a checkpoint id.")


class PredictResponse(BaseModel):
    actions: list[int | list[float]]
    checkpoint_id: str


class PolicyTable(BaseModel):
    checkpoint_id: str
    q_values: list[list[float]]
    greedy_actions: list[int]
    grid: list[list[str]] | None = None


class AgentInfo(BaseModel):
    name: str
    description: str
    paper: str
    observation_spaces: list[str]
    action_spaces: list[str]
    hyperparameters_schema: dict[str, Any]
    defaults: dict[str, Any]
    env_defaults: dict[str, dict[str, Any]]


class EnvInfo(BaseModel):
    id: str
    description: str
    observation_space: dict[str, Any]
    action_space: dict[str, Any]
    env_kwargs_schema: dict[str, Any]
    solved_return: float | None
    agents: list[str]


class Health(BaseModel):
    status: Literal["ok"]
