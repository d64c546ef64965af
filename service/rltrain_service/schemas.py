"""The API's request and response models (apart from the SQLAlchemy models)."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from rltrain_service.spec import JobSpec, StrictModel


class ErrorInfo(BaseModel):
    code: str
    message: str


class ErrorDetail(BaseModel):
    code: str = Field(..., description="Machine-readable: validation_failed, not_found, conflict, ...")
    message: str = Field(..., description="What went wrong, naming the offending field.")
    detail: Any = Field(None, description="For 422: a list of {loc, msg, type}, one per problem.")


class ErrorBody(BaseModel):
    """Every error the API answers: ``{"error": {"code", "message", "detail"}}``."""

    error: ErrorDetail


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


class ResumeInfo(BaseModel):
    attempt: int = Field(..., description="The attempt that resumed.")
    checkpoint_id: str | None = Field(..., description="The checkpoint it resumed from; null: from the start.")
    timestep: int
    corrupt_skipped: int = Field(..., description="Newer checkpoints skipped because they were corrupt.")
    started_over: bool = Field(..., description="True when no checkpoint could be resumed from.")


class JobPublic(JobSpec):
    """A job as the API shows it: its resolved spec (every option, defaults filled in) and its state."""

    model_config = ConfigDict(frozen=False, strict=False, extra="forbid")

    id: str
    status: Literal["queued", "running", "paused", "succeeded", "failed", "cancelled"]
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int
    cancel_requested: bool
    pause_requested: bool
    running_seconds: float
    progress: Progress
    result: Result
    error: ErrorInfo | None
    stale_since: datetime | None = Field(
        None, description="A running job whose worker stopped heartbeating: its last heartbeat. The job goes "
                          "back to the queue when its lease expires (a cancel lands at once).")
    last_resume: ResumeInfo | None = Field(None, description="Where the latest attempt resumed from.")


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
    superseded: bool = Field(False, description="Written by a lost attempt past the checkpoint the job resumed "
                                                "from (only present with include_superseded).")


class MetricsPublic(BaseModel):
    data: list[MetricPublic]
    next_after: int | None


class EventPublic(BaseModel):
    """One entry of a job's event log, as the events WebSocket sends it."""

    seq: int
    type: Literal["status", "metric", "checkpoint", "log"]
    job_id: str
    time: datetime
    data: dict[str, Any]


class EventsPublic(BaseModel):
    data: list[EventPublic]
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
    status: Literal["ok", "unavailable"]
    database: Literal["ok", "unreachable", "unwritable"] = Field(
        ..., description="Whether the API can read and write its database (a write is probed).")
    problem: str | None = Field(None, description="What is wrong, when something is.")
