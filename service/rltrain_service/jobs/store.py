"""What the API does with jobs: create, read, list with a cursor, cancel, and read checkpoints."""

from __future__ import annotations

import base64
import binascii
import hashlib
import logging
import secrets
from collections.abc import Callable
from typing import Any, TypeVar

from pydantic import BaseModel
from sqlalchemy import Row, Select, String, bindparam, cast, exists, func, select
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from rltrain.checkpoint import CheckpointFormatError
from rltrain_service.db import raw_sqlite
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Checkpoint, Group, Job, Sweep, utcnow
from rltrain_service.errors import Conflict, NotFound, RateLimited, ValidationFailed
from rltrain_service.jobs.budget import owner_turn, take_submission
from rltrain_service.jobs.checkpoint_store import CorruptCheckpoint, checkpoint_store, read_verified
from rltrain_service.jobs.events import NewEvent, append_first_events
from rltrain_service.jobs.status import JobStatus, change_status
from rltrain_service.jobs.views import JOB_PUBLIC_COLUMNS, stale_since, status_event_data
from rltrain_service.spec import JobCreate, JobSpec

log = logging.getLogger("rltrain.api")


def new_id(prefix: str) -> str:
    return f"{prefix}_{secrets.token_hex(8)}"


def fingerprint(request: BaseModel) -> str:
    """What identifies a request for idempotency: its validated body, defaults included."""
    return hashlib.sha256(request.model_dump_json().encode()).hexdigest()


Keyed = TypeVar("Keyed", Job, Group, Sweep)


def find_idempotent_row(db: Database, model: type[Keyed], owner: str, key: str, request: BaseModel) -> Keyed | None:
    """The job, group or sweep an earlier request with this Idempotency-Key created, or None; 409 when that
    request's body was another."""
    with db.read() as session:
        row = session.scalar(select(model).where(model.owner == owner, model.idempotency_key == key))
    if row is not None and row.request_fingerprint != fingerprint(request):
        raise Conflict("this Idempotency-Key was already used with a different request",
                       detail={f"{model.__tablename__.removesuffix('s')}_id": row.id})
    return row


def find_idempotent(db: Database, owner: str, key: str, spec: JobCreate) -> Job | None:
    """The job an earlier request with this Idempotency-Key created, or None."""
    return find_idempotent_row(db, Job, owner, key, spec)


# Built once (each submission runs them; building one costs more CPU than running it).
# The statuses are parameters with their values, not a literal list (which SQLAlchemy expands per execution):
# db/raw_sqlite.py runs it on SQLite's own connection.
_ACTIVE_JOBS = select(func.count()).select_from(Job).where(
    Job.owner == bindparam("owner"),
    Job.status.in_([bindparam(f"active_{status}", status.value, type_=String)
                    for status in (JobStatus.QUEUED, JobStatus.RUNNING, JobStatus.PAUSED)]))


def active_jobs(session: Session, owner: str) -> int:
    return raw_sqlite.scalar(session, _ACTIVE_JOBS, {"owner": owner}) or 0


def new_job_row(spec: JobSpec, *, owner: str, idempotency_key: str | None = None,
                fingerprint_: str | None = None) -> Job:
    """A queued job's row for ``spec``: the one place a spec becomes columns."""
    return Job(
        id=new_id("job"), status=JobStatus.QUEUED, spec=spec.model_dump(mode="json"),
        agent=spec.agent, env=spec.env, priority=spec.priority,
        created_at=utcnow(), attempts=0, cancel_requested=False, pause_requested=False,
        progress_timesteps=0, progress_episodes=0, solved=False, last_seq=0, running_seconds=0.0,
        owner=owner, idempotency_key=idempotency_key, request_fingerprint=fingerprint_,
    )


def check_active_limit(session: Session, owner: str, adding: int, max_active: int | None) -> None:
    """429 when the ``adding`` jobs this write transaction has inserted take ``owner`` past ``max_active``
    queued, running or paused ones (the count includes them). Called last in that transaction
    (``admit``), so no other submission can pass the same count meanwhile (SQLite has one writer;
    PostgreSQL takes a per-owner lock), and a submission is one transaction, not two."""
    if max_active is None:
        return
    owner_turn(session, owner)
    active = active_jobs(session, owner)
    if active > max_active:
        what = "a job" if adding == 1 else f"{adding} jobs"
        raise RateLimited(f"user '{owner}' has {active - adding} queued, running or paused jobs; {what} more "
                          f"would pass the limit of {max_active}", 30)


def admit(session: Session, owner: str, adding: int, *, per_minute: int | None, max_active: int | None) -> None:
    """The last step of a submission's write transaction, after its rows are inserted: one place in
    ``owner``'s per-minute budget and room for its ``adding`` jobs under the active-job limit, or
    RateLimited (and the transaction's rollback takes the rows back).

    Last, because on PostgreSQL the owner's concurrent submissions take turns from here to their commit
    (``owner_turn``): a turn then spans the two counts, the NOTIFY and the commit, not the inserts too."""
    take_submission(session, owner, per_minute)
    check_active_limit(session, owner, adding, max_active)


def add_queued(session: Session, job: Job) -> None:
    """Insert a new queued job and its first status event."""
    append_first_events(session, job, [NewEvent("status", status_event_data(job))])


def create_job(db: Database, request: JobCreate, spec: JobSpec, *, owner: str = "local",
               idempotency_key: str | None = None, max_active: int | None = None,
               per_minute: int | None = None) -> tuple[Job, bool]:
    """Store a resolved job as queued, with its first status event; returns (job, created). It counts
    against ``owner``'s active jobs (``max_active``) and submissions per minute (``per_minute``).

    Two concurrent requests with one Idempotency-Key meet at the unique index: the loser gets the
    winner's job.
    """
    job = new_job_row(spec, owner=owner, idempotency_key=idempotency_key,
                      fingerprint_=fingerprint(request) if idempotency_key else None)

    try:
        with db.write() as session:
            add_queued(session, job)
            admit(session, owner, 1, per_minute=per_minute, max_active=max_active)
    except IntegrityError:
        if idempotency_key is None:
            raise
        existing = find_idempotent(db, owner, idempotency_key, request)
        if existing is None:
            raise
        return existing, False
    return job, True


# Every events socket and most job routes run it: built once (building it cost a third of the read).
_JOB_BY_ID = select(Job).where(Job.id == bindparam("job_id"))


def get_job(db: Database, job_id: str, owner: str | None = None) -> Job:
    """The job, if it exists and (when ``owner`` is given) belongs to ``owner``; else NotFound."""
    with db.read() as session:
        job = session.scalar(_JOB_BY_ID, {"job_id": job_id})
    if job is None or (owner is not None and job.owner != owner):
        raise NotFound(f"job '{job_id}' not found")
    return job


_JOB_ROW_BY_ID = select(*(Job.__table__.c[name] for name in JOB_PUBLIC_COLUMNS)).where(
    Job.__table__.c.id == bindparam("job_id"))


def read_job(db: Database, job_id: str, owner: str | None = None) -> Row[Any]:
    """``get_job`` for ``views.job_public`` only: the columns it reads, as a Core row (attributes named as
    the model's), without an ORM session or object: the read of a GET /jobs/{id} (the most frequent
    request) took about 400 us instead of 650 in process (docs/benchmarks.md, nineteenth session).
    ``get_job`` is the plain version (tests/test_views.py holds their views equal)."""
    with db.read_connection() as connection:
        row = connection.execute(_JOB_ROW_BY_ID, {"job_id": job_id}).first()
    if row is None or (owner is not None and row.owner != owner):
        raise NotFound(f"job '{job_id}' not found")
    return row


def _owned_for_update(session, job_id: str, owner: str | None) -> Job:
    job = session.scalars(select(Job).where(Job.id == job_id).with_for_update()).first()
    if job is None or (owner is not None and job.owner != owner):
        raise NotFound(f"job '{job_id}' not found")
    return job


def encode_cursor(pk: int) -> str:
    return base64.urlsafe_b64encode(f"v1:{pk}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> int:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        version, _, pk = raw.partition(":")
        value = int(pk)
        if version != "v1" or not 0 < value < 2**62:
            raise ValueError
        return value
    except (ValueError, binascii.Error, UnicodeDecodeError):
        raise ValidationFailed.at(["cursor"], "not a cursor this server issued") from None


R = TypeVar("R", Job, Group, Sweep)


def newest_first(db: Database, model: type[R], query: Select[Any], limit: int,
                 cursor: str | None) -> tuple[list[R], str | None]:
    """One page of ``query``'s rows, newest first; ``next_cursor`` continues after the last one returned."""
    if cursor:
        query = query.where(model.pk < decode_cursor(cursor))
    with db.read() as session:
        rows = list(session.scalars(query.order_by(model.pk.desc()).limit(limit + 1)))
    return rows[:limit], encode_cursor(rows[limit - 1].pk) if len(rows) > limit else None


def list_jobs(db: Database, *, owner: str, status: str | None, agent: str | None, env: str | None,
              limit: int, cursor: str | None, tag: str | None = None) -> tuple[list[Job], str | None]:
    """The owner's jobs, newest first; ``next_cursor`` continues after the last job returned."""
    query = select(Job).where(Job.owner == owner)
    if status:
        query = query.where(Job.status == status)
    if agent:
        query = query.where(Job.agent == agent)
    if env:
        query = query.where(Job.env == env)
    if tag:
        query = query.where(_tagged(db, tag))
    return newest_first(db, Job, query, limit, cursor)


def _tagged(db: Database, tag: str) -> Any:
    """Whether the job's spec lists ``tag`` among its tags, in the database's own JSON functions."""
    if db.engine.dialect.name == "postgresql":
        return cast(Job.spec["tags"], JSONB).contains([tag])
    tags = func.json_each(Job.spec, "$.tags").table_valued("value")
    return exists(select(1).select_from(tags).where(tags.c.value == tag))


def request_cancel(db: Database, job_id: str, owner: str | None = None,
                   stale_after_seconds: float | None = None, reason: str | None = None) -> Job:
    """Cancel a queued or paused job at once; ask a running job's worker to stop (within about a second).

    ``reason`` (a key of ``status.CANCEL_REASONS``, such as ``pruned``) becomes the cancelled job's error.
    A running job whose worker stopped heartbeating ``stale_after_seconds`` ago is cancelled at once: its
    lease goes with the status, so the worker, should it come back, can write nothing more (the queue's
    fencing), and no other worker claims it when the lease would have expired.
    """
    with db.write() as session:
        job = _owned_for_update(session, job_id, owner)
        if JobStatus(job.status).is_terminal():
            raise Conflict(f"job '{job_id}' already {job.status}", detail={"status": job.status})
        job.cancel_reason = reason or job.cancel_reason
        gone = stale_after_seconds is not None and stale_since(job, stale_after_seconds) is not None
        if job.status in (JobStatus.QUEUED, JobStatus.PAUSED) or gone:
            note = []
            if gone:
                note = [NewEvent("log", {"level": "warning", "message": f"cancelled while its worker {job.worker_id} "
                                         f"was not heartbeating (last at {job.heartbeat_at:%H:%M:%S} UTC)"})]
            change_status(session, job, JobStatus.CANCELLED, events_before=note)
        else:
            job.cancel_requested = True
    return job


def request_pause(db: Database, job_id: str, owner: str | None = None) -> Job:
    """Pause a queued job at once; ask a running job's worker to checkpoint and stop."""
    with db.write() as session:
        job = _owned_for_update(session, job_id, owner)
        if job.status == JobStatus.QUEUED:
            change_status(session, job, JobStatus.PAUSED)
        elif job.status == JobStatus.RUNNING:
            job.pause_requested = True
        elif job.status != JobStatus.PAUSED:
            raise Conflict(f"job '{job_id}' is {job.status} and cannot be paused", detail={"status": job.status})
    return job


def resume(db: Database, job_id: str, owner: str | None = None) -> Job:
    """Queue a paused job again; the next worker continues it from its latest checkpoint."""
    with db.write() as session:
        job = _owned_for_update(session, job_id, owner)
        if job.status == JobStatus.RUNNING and job.pause_requested:
            job.pause_requested = False  # the pause has not landed yet: call it off
            return job
        if job.status != JobStatus.PAUSED:
            raise Conflict(f"job '{job_id}' is {job.status}, not paused", detail={"status": job.status})
        change_status(session, job, JobStatus.QUEUED)
    return job


def list_checkpoints(db: Database, job_id: str, owner: str | None = None) -> list[Checkpoint]:
    get_job(db, job_id, owner)
    with db.read() as session:
        return list(session.scalars(select(Checkpoint).where(Checkpoint.job_id == job_id).order_by(Checkpoint.pk)))


def checkpoint_candidates(db: Database, job_id: str, ref: str, owner: str | None = None) -> list[Checkpoint]:
    """The checkpoints ``ref`` may stand for, in the order to try them: for an id, that one; for ``best``,
    every checkpoint by eval return, best first (a job without evaluations: newest first); for
    ``latest``, newest first. A reader takes the first intact one (``first_intact``)."""
    get_job(db, job_id, owner)
    query = select(Checkpoint).where(Checkpoint.job_id == job_id)
    if ref == "latest":
        query = query.order_by(Checkpoint.timestep.desc(), Checkpoint.pk.desc())
    elif ref == "best":
        query = query.order_by(Checkpoint.eval_return.is_(None), Checkpoint.eval_return.desc(),
                               Checkpoint.timestep.desc(), Checkpoint.pk.desc())
    else:
        query = query.where(Checkpoint.id == ref)
    with db.read() as session:
        candidates = list(session.scalars(query))
    if not candidates:
        raise NotFound(f"job '{job_id}' has no checkpoint '{ref}'")
    return candidates


T = TypeVar("T")


def first_intact(candidates: list[Checkpoint], read: Callable[[Checkpoint], T]) -> T:
    """``read`` of the first candidate that is intact. One that is corrupt (``read`` raises
    CorruptCheckpoint or CheckpointFormatError) is logged and skipped; 409 when none is left."""
    problems = []
    for checkpoint in candidates:
        try:
            return read(checkpoint)
        except (CorruptCheckpoint, CheckpointFormatError) as exc:
            problems.append(str(exc) if isinstance(exc, CorruptCheckpoint)
                            else f"checkpoint '{checkpoint.id}' cannot be read: {exc}")
            if len(candidates) > 1:
                log.warning("job %s: skipping checkpoint %s, which is corrupt (%s); trying the next one",
                            checkpoint.job_id, checkpoint.id, exc)
    if len(candidates) == 1:
        raise Conflict(problems[0], detail={"checkpoint_id": candidates[0].id})
    raise Conflict(f"none of the job's {len(candidates)} checkpoints is intact: {'; '.join(problems[:3])}",
                   detail={"corrupt": [c.id for c in candidates]})


def checkpoint_bytes(db: Database, checkpoint: Checkpoint) -> bytes:
    """The checkpoint's bytes from the checkpoint store, checked against its sha256 (raises CorruptCheckpoint)."""
    return read_verified(checkpoint_store(db), checkpoint.id, checkpoint.sha256)
