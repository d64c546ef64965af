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


class Manifest(BaseModel):
    job: dict[str, Any] = Field(..., description="The resolved spec as a POST /jobs body (seed included).")
    seed: int
    versions: dict[str, str] | None = Field(
        ..., description="Library versions of the worker that trained the latest attempt (null until claimed).")
    device: str | None = Field(..., description="Where the latest attempt trained (null until claimed).")
    service_version: str
    packed_with: list[str] = Field([], description=(
        "The jobs of its packed group (pack > 1) its latest attempt trained with, as one batched model; "
        "[] when it trained alone."))
    executor: str | None = Field(None, description="What ran the latest attempt: local or ray (null until claimed).")
    node: dict[str, Any] | None = Field(
        None, description="The Ray node the latest attempt ran on (node_id, host, pid); null on a local worker.")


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
    group_id: str | None = Field(None, description="The group this job is one seed of (POST /groups).")
    queued_reason: str | None = Field(
        None, description="Why a queued job waits: no node of any running executor has what its resources ask "
                          "for. Cleared when it is claimed.")
    manifest: Manifest | None = Field(None, description="What trains the job again the same way (POST "
                                                        "manifest.job to /jobs), and where it trained.")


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


class SeriesPublic(BaseModel):
    """One metric as a chart draws it (``GET /jobs/{id}/series``)."""

    kind: Literal["episode", "train", "eval"]
    metric: str
    timestep: list[int]
    value: list[float] = Field(..., description="Each point, or its bucket's mean when downsampled.")
    min: list[float] = Field(..., description="The bucket's smallest value (the point itself when not downsampled).")
    max: list[float] = Field(..., description="The bucket's largest value.")
    points: int = Field(..., description="How many points the metric has in all.")
    downsampled: bool
    last_seq: int = Field(..., description="The newest event read: follow the events WebSocket after it.")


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
    auth: bool = Field(True, description="Whether the API asks for a key (false: serve --no-auth on loopback).")


class SummaryPublic(BaseModel):
    """Aggregates of one number per seed."""

    n: int
    mean: float
    std: float
    median: float
    iqm: float = Field(..., description="Interquartile mean: the mean of the middle 50 % of seeds.")
    iqm_ci_low: float = Field(..., description="95 % bootstrap confidence interval of the IQM, low end.")
    iqm_ci_high: float


class CurvePublic(BaseModel):
    """One metric over seeds on a common timestep grid (each seed interpolated onto it, never past its
    first or last point). Where a gap leaves too few seeds the aggregates are null."""

    kind: Literal["episode", "train", "eval"]
    timestep: list[float]
    n_seeds: list[int] = Field(..., description="Seeds with data at each grid point.")
    mean: list[float | None]
    std: list[float | None]
    median: list[float | None]
    iqm: list[float | None]
    iqm_ci_low: list[float | None]
    iqm_ci_high: list[float | None]
    seeds_with_data: int
    min_seeds: int = Field(..., description="Seeds a grid point needs (min_seed_fraction of seeds_with_data).")
    cut_at: float | None = Field(..., description="Where the curve stops early because fewer seeds reach further.")
    note: str | None


class SeedResult(BaseModel):
    job_id: str
    seed: int
    status: str
    timesteps: int
    final_eval_return: float | None
    best_eval_return: float | None
    solved: bool = Field(..., description="An evaluation reached the solved threshold.")
    steps_to_solve: int | None = Field(..., description="The timestep of the first evaluation that did.")


class FinalTable(BaseModel):
    seeds: list[SeedResult]
    final_eval_return: SummaryPublic | None = Field(..., description="Over each seed's last evaluation.")
    best_eval_return: SummaryPublic | None
    solved_threshold: float | None
    fraction_solved: float
    steps_to_solve: SummaryPublic | None = Field(..., description="Over the seeds that solved.")


class GroupPublic(BaseModel):
    id: str
    name: str | None
    created_at: datetime
    seeds: list[int]
    job_ids: list[str] = Field(..., description="One job per seed, in the order of seeds.")
    status: dict[str, int] = Field(..., description="How many of the group's jobs have each status.")
    state: Literal["running", "queued", "paused", "finished"] = Field(
        ..., description="running if any job runs, else queued if any waits, else paused if any is, else finished.")
    job: dict[str, Any] = Field(..., description="The resolved job spec every seed shares (without its seed).")
    pack: int = Field(1, description="Up to this many of its seeds train together in one worker process.")
    curves: dict[str, CurvePublic | None] | None = Field(
        None, description="GET /groups/{id} only: per metric its aggregate curve (null: no seed has it yet).")
    final: FinalTable | None = Field(
        None, description="GET /groups/{id} only: final performance per seed and over seeds.")


class GroupsPublic(BaseModel):
    data: list[GroupPublic]
    next_cursor: str | None


class TrialPublic(BaseModel):
    number: int
    hyperparameters: dict[str, Any] = Field(..., description="What this trial sets, over the sweep's job.")
    group_id: str | None = Field(..., description="The group of seeds that trains it (GET /groups/{id}); null "
                                                   "when the agent refused its hyperparameters.")
    state: Literal["running", "complete", "pruned", "failed"]
    error: str | None = Field(None, description="Why the agent refused the trial's hyperparameters.")
    objective: float | None = Field(..., description="The sweep's objective over the trial's seeds (complete only).")
    last_intermediate: float | None = Field(..., description="The aggregate at its latest evaluation so far.")
    evaluations: int
    created_at: datetime
    finished_at: datetime | None


class SweepPublic(BaseModel):
    id: str
    name: str | None
    status: Literal["running", "finished", "cancelled"]
    created_at: datetime
    finished_at: datetime | None
    request: dict[str, Any] = Field(..., description="The sweep as submitted, defaults filled in.")
    trial_counts: dict[str, int]
    trials: list[TrialPublic] = Field(..., description="Complete trials best first, then running, pruned, failed.")
    best: TrialPublic | None


class SweepsPublic(BaseModel):
    data: list[SweepPublic]
    next_cursor: str | None
