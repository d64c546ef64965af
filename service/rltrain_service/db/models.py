"""SQLAlchemy models: jobs, their event log (status changes, metrics, checkpoints, logs), the metrics'
series as packed arrays, and checkpoints.

Checkpoint bytes live in the database too (``checkpoint_blobs``, behind the checkpoint store), so one
SQLite file holds the whole state.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, cast

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Table,
    Text,
    TypeDecorator,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# SQLite only autoincrements an INTEGER PRIMARY KEY; PostgreSQL gets a 64-bit key.
BigPK = BigInteger().with_variant(Integer(), "sqlite")


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite stores them naive)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class Job(Base):
    __tablename__ = "jobs"

    pk: Mapped[int] = mapped_column(BigPK, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(40), unique=True)
    status: Mapped[str] = mapped_column(String(16))
    agent: Mapped[str] = mapped_column(String(64))
    env: Mapped[str] = mapped_column(String(64))
    # The resolved JobSpec (rltrain_service/spec.py), stored as it is; agent, env and priority are
    # copies the queue and the listing query (written from the spec by jobs/store.py only).
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)
    priority: Mapped[int] = mapped_column(Integer)

    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    attempts: Mapped[int] = mapped_column(Integer, default=0)

    worker_id: Mapped[str | None] = mapped_column(String(200))
    lease_token: Mapped[str | None] = mapped_column(String(64))
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)

    progress_timesteps: Mapped[int] = mapped_column(BigInteger, default=0)
    progress_episodes: Mapped[int] = mapped_column(BigInteger, default=0)
    steps_per_second: Mapped[float | None] = mapped_column(Float)
    progress_updated_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    last_eval_return: Mapped[float | None] = mapped_column(Float)
    best_eval_return: Mapped[float | None] = mapped_column(Float)
    solved: Mapped[bool] = mapped_column(Boolean, default=False)
    mean_return_last_100: Mapped[float | None] = mapped_column(Float)
    error_code: Mapped[str | None] = mapped_column(String(64))
    error_message: Mapped[str | None] = mapped_column(Text)

    last_seq: Mapped[int] = mapped_column(BigInteger, default=0)

    owner: Mapped[str] = mapped_column(String(100), default="local")
    pause_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    running_seconds: Mapped[float] = mapped_column(Float, default=0.0)
    idempotency_key: Mapped[str | None] = mapped_column(String(200))
    request_fingerprint: Mapped[str | None] = mapped_column(String(64))
    # The id of the worker's last write to the job (jobs/queue.new_write_id): a retried write that
    # already landed finds it here.
    last_write_id: Mapped[str | None] = mapped_column(String(32))
    # Where the latest attempt resumed from (worker/attempt.py); None for a job that never resumed.
    last_resume: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    # Where the latest attempt trains (library versions, device), written by the worker that claims it:
    # with the spec, the job's manifest (jobs/views.job_manifest). None until a worker claims it.
    runtime: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    # Why a cancel was asked for, when not by its owner (``pruned`` by a sweep): the cancelled job's error code.
    cancel_reason: Mapped[str | None] = mapped_column(String(64))
    # The group the job is one seed of (groups/store.py); None for a job submitted alone.
    group_id: Mapped[str | None] = mapped_column(ForeignKey("groups.id", ondelete="SET NULL"))
    # Why a queued job is not claimed: no node of any live executor has what its resources ask for
    # (jobs/capacity.py). Cleared when a worker claims it.
    queued_reason: Mapped[str | None] = mapped_column(Text)

    __table_args__ = (
        Index("ix_jobs_queue", "status", "priority", "pk"),
        Index("ix_jobs_owner", "owner", "pk"),
        Index("ix_jobs_owner_status", "owner", "status"),
        Index("uq_jobs_owner_idempotency_key", "owner", "idempotency_key", unique=True),
        Index("ix_jobs_group", "group_id"),
    )


class Group(Base):
    """Jobs that differ only in their seed (``POST /groups``): one row, and ``jobs.group_id`` on each."""

    __tablename__ = "groups"

    pk: Mapped[int] = mapped_column(BigPK, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(40), unique=True)
    owner: Mapped[str] = mapped_column(String(100))
    name: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    # The resolved JobSpec every seed shares, without its seed; and the seeds, in the order given.
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)
    seeds: Mapped[list[int]] = mapped_column(JSON)
    # How many of its queued jobs one worker claims together and trains packed (1: each alone).
    pack: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    idempotency_key: Mapped[str | None] = mapped_column(String(200))
    request_fingerprint: Mapped[str | None] = mapped_column(String(64))

    __table_args__ = (
        Index("ix_groups_owner", "owner", "pk"),
        Index("uq_groups_owner_idempotency_key", "owner", "idempotency_key", unique=True),
    )


class Sweep(Base):
    """A hyperparameter search (``POST /sweeps``): its request, and one ``sweep_trials`` row per trial."""

    __tablename__ = "sweeps"

    pk: Mapped[int] = mapped_column(BigPK, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(40), unique=True)
    owner: Mapped[str] = mapped_column(String(100))
    name: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    # running | finished | cancelled (sweeps/store.py)
    status: Mapped[str] = mapped_column(String(16))
    # The SweepCreate as validated (every trial's job starts from its ``job``).
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    idempotency_key: Mapped[str | None] = mapped_column(String(200))
    request_fingerprint: Mapped[str | None] = mapped_column(String(64))

    __table_args__ = (Index("ix_sweeps_owner", "owner", "pk"), Index("ix_sweeps_status", "status"),
                      Index("uq_sweeps_owner_idempotency_key", "owner", "idempotency_key", unique=True))


class SweepTrial(Base):
    """One trial of a sweep: its hyperparameters, the group that trains them, and how it ended."""

    __tablename__ = "sweep_trials"

    pk: Mapped[int] = mapped_column(BigPK, primary_key=True, autoincrement=True)
    sweep_id: Mapped[str] = mapped_column(ForeignKey("sweeps.id", ondelete="CASCADE"))
    number: Mapped[int] = mapped_column(Integer)
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    # None for a trial whose sampled hyperparameters the agent refused (state failed, ``error`` says why)
    group_id: Mapped[str | None] = mapped_column(ForeignKey("groups.id"))
    # running | complete | pruned | failed
    state: Mapped[str] = mapped_column(String(16))
    error: Mapped[str | None] = mapped_column(Text)
    objective: Mapped[float | None] = mapped_column(Float)
    # The aggregate at each evaluation so far (index -> value), what the pruner compares
    intermediate: Mapped[dict[str, float]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)

    __table_args__ = (UniqueConstraint("sweep_id", "number", name="uq_sweep_trials_number"),)


class Event(Base):
    """One entry of a job's event log; ``seq`` is strictly increasing per job."""

    __tablename__ = "events"

    pk: Mapped[int] = mapped_column(BigPK, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(BigInteger)
    type: Mapped[str] = mapped_column(String(16))
    kind: Mapped[str | None] = mapped_column(String(16))
    timestep: Mapped[int | None] = mapped_column(BigInteger)
    episode: Mapped[int | None] = mapped_column(BigInteger)
    time: Mapped[datetime] = mapped_column(UTCDateTime)
    data: Mapped[dict[str, Any]] = mapped_column(JSON)
    # A metric that an attempt wrote after the checkpoint the next attempt resumed from: left out of
    # /metrics and the socket's replay by default, so a resumed job's history reads as one run.
    superseded: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())

    __table_args__ = (
        UniqueConstraint("job_id", "seq", name="uq_events_job_seq"),
        Index("ix_events_job_type_seq", "job_id", "type", "seq"),
        Index("ix_events_job_type_kind_seq", "job_id", "type", "kind", "seq"),  # one kind's metrics, in order
    )


class MetricChunk(Base):
    """Consecutive points of one metric of one kind of a job's metric events, as packed arrays: what
    GET /series reads (jobs/metric_chunks.py). Derived from the events (written in the same transaction,
    superseded points removed with their events' mark), so a chart of 200k points reads a few hundred
    rows, not 200k rows and their JSON."""

    __tablename__ = "metric_chunks"

    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16), primary_key=True)
    name: Mapped[str] = mapped_column(Text, primary_key=True)
    first_seq: Mapped[int] = mapped_column(BigInteger, primary_key=True)
    last_seq: Mapped[int] = mapped_column(BigInteger)
    points: Mapped[int] = mapped_column(Integer)
    seqs: Mapped[bytes] = mapped_column(LargeBinary)  # little-endian int64 each
    timesteps: Mapped[bytes] = mapped_column(LargeBinary)  # little-endian int64 each
    metric_values: Mapped[bytes] = mapped_column(LargeBinary)  # little-endian float64 each


class Checkpoint(Base):
    __tablename__ = "checkpoints"

    pk: Mapped[int] = mapped_column(BigPK, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(40), unique=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(16))
    timestep: Mapped[int] = mapped_column(BigInteger)
    episode: Mapped[int] = mapped_column(BigInteger)
    eval_return: Mapped[float | None] = mapped_column(Float)
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    event_seq: Mapped[int | None] = mapped_column(BigInteger)  # the seq of its checkpoint event


class CheckpointBlob(Base):
    """A checkpoint's bytes, as the database checkpoint store keeps them (jobs/checkpoint_store.py)."""

    __tablename__ = "checkpoint_blobs"

    checkpoint_id: Mapped[str] = mapped_column(String(40), primary_key=True)
    payload: Mapped[bytes] = mapped_column(LargeBinary)


class ApiKey(Base):
    """An API key, stored as the sha256 of its secret; ``prefix`` is what listings show of it."""

    __tablename__ = "api_keys"

    pk: Mapped[int] = mapped_column(BigPK, primary_key=True, autoincrement=True)
    id: Mapped[str] = mapped_column(String(40), unique=True)
    user: Mapped[str] = mapped_column(String(100))
    name: Mapped[str | None] = mapped_column(String(200))
    prefix: Mapped[str] = mapped_column(String(16))
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    last_used_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


class HealthProbe(Base):
    """One row that ``/healthz`` rewrites: a real write, so a full disk or a read-only database shows."""

    __tablename__ = "health_probe"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    checked_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


class Submission(Base):
    """An accepted submission (a job, a group, a sweep) of the last minute: the per-minute budget every
    API process counts against (jobs/budget.py). Rows older than the window go as new ones come."""

    __tablename__ = "submissions"

    pk: Mapped[int] = mapped_column(BigPK, primary_key=True, autoincrement=True)
    owner: Mapped[str] = mapped_column(String(100))
    at: Mapped[datetime] = mapped_column(UTCDateTime)

    __table_args__ = (Index("ix_submissions_owner_at", "owner", "at"),)


class Executor(Base):
    """A claimer that is running (a local worker process, or the Ray executor's claimer) and the nodes it
    places jobs on, each ``{"node_id", "num_cpus", "num_gpus", "memory"}`` (totals); renewed while it
    runs (jobs/capacity.py)."""

    __tablename__ = "executors"

    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    nodes: Mapped[list[dict[str, Any]]] = mapped_column(JSON)
    seen_at: Mapped[datetime] = mapped_column(UTCDateTime)


# The models' Core tables, typed (``Model.__table__`` is a FromClause to the type checker): the hot
# writes (events, checkpoints, the heartbeat) go through these, not through the ORM.
JOBS = cast(Table, Job.__table__)
EVENTS = cast(Table, Event.__table__)
CHECKPOINTS = cast(Table, Checkpoint.__table__)
CHECKPOINT_BLOBS = cast(Table, CheckpointBlob.__table__)
METRIC_CHUNKS = cast(Table, MetricChunk.__table__)
SUBMISSIONS = cast(Table, Submission.__table__)
