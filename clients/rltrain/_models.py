"""Typed views of the API's JSON. Unknown fields are kept, so a newer server does not break an older SDK."""

from __future__ import annotations

from datetime import datetime
from typing import Any, TypedDict

from pydantic import BaseModel, ConfigDict

TERMINAL_STATUSES = frozenset({"succeeded", "failed", "cancelled"})


class _Model(BaseModel):
    model_config = ConfigDict(extra="allow")


class EvalOptions(TypedDict, total=False):
    every_timesteps: int | None
    episodes: int


class CheckpointOptions(TypedDict, total=False):
    every_timesteps: int | None
    every_seconds: float | None
    keep_last: int


class ResourceOptions(TypedDict, total=False):
    num_cpus: float
    num_gpus: float
    memory: int | None


class JobFields(TypedDict, total=False):
    """The fields of a job submission (the server's ``JobCreate``), as ``submit()`` takes them; a test
    holds them equal to the server's OpenAPI document."""

    agent: str
    env: str
    env_kwargs: dict[str, Any]
    hyperparameters: dict[str, Any]
    total_timesteps: int | None
    total_episodes: int | None
    seed: int | None
    eval: EvalOptions
    stop_on_eval_return: float | None
    checkpoint: CheckpointOptions
    name: str | None
    tags: list[str]
    priority: int
    time_limit_seconds: float | None
    resources: ResourceOptions
    device: str


class Progress(_Model):
    timesteps: int
    episodes: int
    fraction: float
    steps_per_second: float | None = None
    eta_seconds: float | None = None


class Result(_Model):
    last_eval_return: float | None = None
    best_eval_return: float | None = None
    solved: bool = False
    mean_return_last_100: float | None = None


class JobError(_Model):
    code: str
    message: str


class ResumeInfo(_Model):
    """Where a job's latest attempt resumed from (``started_over``: from timestep 0)."""

    attempt: int
    checkpoint_id: str | None = None
    timestep: int = 0
    corrupt_skipped: int = 0
    started_over: bool = False


class Job(_Model):
    """A training job as the server reports it."""

    id: str
    status: str
    agent: str
    env: str
    env_kwargs: dict[str, Any]
    hyperparameters: dict[str, Any]
    seed: int
    total_timesteps: int | None = None
    total_episodes: int | None = None
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    attempts: int
    progress: Progress
    result: Result
    error: JobError | None = None
    name: str | None = None
    tags: list[str] = []
    priority: int = 0
    eval: dict[str, Any] = {}
    checkpoint: dict[str, Any] = {}
    stop_on_eval_return: float | None = None
    time_limit_seconds: float | None = None
    stale_since: datetime | None = None  # running, but its worker stopped heartbeating at this time
    last_resume: ResumeInfo | None = None
    group_id: str | None = None  # the group this job is one seed of
    resources: dict[str, Any] = {}  # num_cpus, num_gpus, memory (null: the job's estimate)
    device: str = "auto"
    queued_reason: str | None = None  # why a queued job waits: no node of any executor has what it asks for
    # what trains the job again the same way (manifest["job"] is a submit() body) and where it trained
    manifest: dict[str, Any] | None = None

    @property
    def is_finished(self) -> bool:
        return self.status in TERMINAL_STATUSES


class JobPage(_Model):
    data: list[Job]
    next_cursor: str | None = None


class Metric(_Model):
    seq: int
    kind: str
    timestep: int
    episode: int
    values: dict[str, float]
    time: datetime


class Checkpoint(_Model):
    id: str
    timestep: int
    episode: int
    kind: str
    eval_return: float | None = None
    sha256: str
    size_bytes: int
    created_at: datetime


class Event(_Model):
    """One message of a job's live event stream."""

    seq: int
    type: str
    job_id: str
    time: datetime
    data: dict[str, Any]

    @property
    def is_terminal(self) -> bool:
        return self.type == "status" and self.data.get("status") in TERMINAL_STATUSES


class Health(_Model):
    status: str  # ok | unavailable
    database: str = "ok"  # ok | unreachable | unwritable
    problem: str | None = None
    auth: bool = True  # whether the server asks for a key


class PolicyTable(_Model):
    """A tabular agent's greedy policy: the Q-table, the greedy action per state, GridWorld's grid."""

    checkpoint_id: str
    q_values: list[list[float]]
    greedy_actions: list[int]
    grid: list[list[str]] | None = None


class AgentInfo(_Model):
    """One agent of the server's catalogue (``GET /agents``)."""

    name: str
    description: str
    paper: str = ""
    observation_spaces: list[str]
    action_spaces: list[str]
    hyperparameters_schema: dict[str, Any]
    defaults: dict[str, Any]
    env_defaults: dict[str, dict[str, Any]] = {}


class EnvInfo(_Model):
    """One environment of the server's catalogue (``GET /envs``)."""

    id: str
    description: str
    observation_space: dict[str, Any]
    action_space: dict[str, Any]
    env_kwargs_schema: dict[str, Any]
    solved_return: float | None = None
    agents: list[str] = []


class Summary(_Model):
    """Aggregates of one number per seed: mean, std, median, IQM and the IQM's 95 % bootstrap interval."""

    n: int
    mean: float
    std: float
    median: float
    iqm: float
    iqm_ci_low: float
    iqm_ci_high: float


class Curve(_Model):
    """One metric over a group's seeds on a common timestep grid (null where too few seeds have data)."""

    kind: str
    timestep: list[float]
    n_seeds: list[int]
    mean: list[float | None]
    std: list[float | None]
    median: list[float | None]
    iqm: list[float | None]
    iqm_ci_low: list[float | None]
    iqm_ci_high: list[float | None]
    seeds_with_data: int
    min_seeds: int
    cut_at: float | None = None
    note: str | None = None


class SeedResult(_Model):
    job_id: str
    seed: int
    status: str
    timesteps: int
    final_eval_return: float | None = None
    best_eval_return: float | None = None
    solved: bool = False
    steps_to_solve: int | None = None


class FinalTable(_Model):
    seeds: list[SeedResult]
    final_eval_return: Summary | None = None
    best_eval_return: Summary | None = None
    solved_threshold: float | None = None
    fraction_solved: float = 0.0
    steps_to_solve: Summary | None = None


class Group(_Model):
    """A group: one job spec trained once per seed; ``curves`` and ``final`` when read with ``group()``."""

    id: str
    name: str | None = None
    created_at: datetime
    seeds: list[int]
    job_ids: list[str]
    status: dict[str, int]
    state: str  # running | queued | paused | finished
    job: dict[str, Any]
    pack: int = 1  # up to this many seeds train together in one worker process
    curves: dict[str, Curve | None] | None = None
    final: FinalTable | None = None

    @property
    def is_finished(self) -> bool:
        return self.state == "finished"


class GroupPage(_Model):
    data: list[Group]
    next_cursor: str | None = None


class Trial(_Model):
    """One trial of a sweep: its hyperparameters, the group of seeds that trains them, how it ended."""

    number: int
    hyperparameters: dict[str, Any]
    group_id: str | None = None  # None: the agent refused its hyperparameters (see error)
    state: str  # running | complete | pruned | failed
    error: str | None = None
    objective: float | None = None
    last_intermediate: float | None = None
    evaluations: int = 0
    created_at: datetime
    finished_at: datetime | None = None


class Sweep(_Model):
    """A hyperparameter search: its trials ranked by objective (complete ones best first) and the best."""

    id: str
    name: str | None = None
    status: str  # running | finished | cancelled
    created_at: datetime
    finished_at: datetime | None = None
    request: dict[str, Any]
    trial_counts: dict[str, int]
    trials: list[Trial]
    best: Trial | None = None

    @property
    def is_finished(self) -> bool:
        return self.status != "running"


class SweepPage(_Model):
    data: list[Sweep]
    next_cursor: str | None = None
