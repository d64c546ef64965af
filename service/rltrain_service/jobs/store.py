"""What the API does with jobs: create, read, list with a cursor, cancel, and read checkpoints."""

from __future__ import annotations

import base64
import binascii
import hashlib
import secrets

from sqlalchemy import select

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Checkpoint, Job, utcnow
from rltrain_service.errors import Conflict, NotFound, ValidationFailed
from rltrain_service.jobs.events import NewEvent, append_events
from rltrain_service.jobs.spec import ResolvedJob
from rltrain_service.jobs.status import JobStatus
from rltrain_service.jobs.views import status_event_data
from rltrain_service.schemas import JobCreate


def new_id(prefix: str) -> str:
    return f"{prefix}_{secrets.token_hex(8)}"


def create_job(db: Database, spec: JobCreate, resolved: ResolvedJob) -> Job:
    """Store a validated job as queued, with its first status event."""
    job = Job(
        id=new_id("job"),
        status=JobStatus.QUEUED,
        agent=resolved.agent,
        env=resolved.env,
        env_kwargs=resolved.env_kwargs,
        hyperparameters=resolved.hyperparameters,
        seed=resolved.seed,
        total_timesteps=spec.total_timesteps,
        total_episodes=spec.total_episodes,
        eval_every_timesteps=spec.eval.every_timesteps,
        eval_episodes=spec.eval.episodes,
        stop_on_eval_return=spec.stop_on_eval_return,
        solved_return=resolved.solved_return,
        checkpoint_every_timesteps=spec.checkpoint.every_timesteps,
        checkpoint_keep_last=spec.checkpoint.keep_last,
        name=spec.name,
        tags=list(spec.tags),
        priority=spec.priority,
        created_at=utcnow(),
        attempts=0,
        cancel_requested=False,
        progress_timesteps=0,
        progress_episodes=0,
        solved=False,
        last_seq=0,
    )
    with db.write() as session:
        session.add(job)
        session.flush()
        append_events(session, job.id, [NewEvent("status", status_event_data(job))])
    return job


def get_job(db: Database, job_id: str) -> Job:
    with db.read() as session:
        job = session.scalar(select(Job).where(Job.id == job_id))
    if job is None:
        raise NotFound(f"job '{job_id}' not found")
    return job


def _encode_cursor(pk: int) -> str:
    return base64.urlsafe_b64encode(f"v1:{pk}".encode()).decode().rstrip("=")


def _decode_cursor(cursor: str) -> int:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        version, _, pk = raw.partition(":")
        if version != "v1":
            raise ValueError
        return int(pk)
    except (ValueError, binascii.Error, UnicodeDecodeError):
        raise ValidationFailed.at(["cursor"], "not a cursor this server issued") from None


def list_jobs(db: Database, *, status: str | None, agent: str | None, env: str | None,
              limit: int, cursor: str | None) -> tuple[list[Job], str | None]:
    """Newest first; ``next_cursor`` continues after the last job returned."""
    query = select(Job)
    if status:
        query = query.where(Job.status == status)
    if agent:
        query = query.where(Job.agent == agent)
    if env:
        query = query.where(Job.env == env)
    if cursor:
        query = query.where(Job.pk < _decode_cursor(cursor))
    with db.read() as session:
        jobs = list(session.scalars(query.order_by(Job.pk.desc()).limit(limit + 1)))
    next_cursor = _encode_cursor(jobs[limit - 1].pk) if len(jobs) > limit else None
    return jobs[:limit], next_cursor


def request_cancel(db: Database, job_id: str) -> Job:
    """Cancel a queued job at once; ask a running job's worker to stop (it polls within a second)."""
    with db.write() as session:
        job = session.scalar(select(Job).where(Job.id == job_id))
        if job is None:
            raise NotFound(f"job '{job_id}' not found")
        if JobStatus(job.status).is_terminal():
            raise Conflict(f"job '{job_id}' already {job.status}", detail={"status": job.status})
        if job.status == JobStatus.QUEUED:
            job.status = JobStatus.CANCELLED
            job.finished_at = utcnow()
            job.lease_token = None
            session.flush()
            append_events(session, job.id, [NewEvent("status", status_event_data(job))])
        else:
            job.cancel_requested = True
    return job


def list_checkpoints(db: Database, job_id: str) -> list[Checkpoint]:
    get_job(db, job_id)
    with db.read() as session:
        return list(session.scalars(select(Checkpoint).where(Checkpoint.job_id == job_id).order_by(Checkpoint.pk)))


def get_checkpoint(db: Database, job_id: str, ref: str, with_payload: bool = True) -> Checkpoint:
    """A checkpoint by id, or ``best`` (highest eval return) or ``latest`` (most recent)."""
    get_job(db, job_id)
    query = select(Checkpoint).where(Checkpoint.job_id == job_id)
    if ref == "latest":
        query = query.order_by(Checkpoint.timestep.desc(), Checkpoint.pk.desc())
    elif ref == "best":
        # The best evaluation; a job without evaluations falls back to its latest checkpoint.
        query = query.order_by(Checkpoint.eval_return.is_(None), Checkpoint.eval_return.desc(),
                               Checkpoint.pk.desc())
    else:
        query = query.where(Checkpoint.id == ref)
    with db.read() as session:
        checkpoint = session.scalars(query.limit(1)).first()
        if checkpoint is not None and with_payload:
            _ = checkpoint.payload
    if checkpoint is None:
        raise NotFound(f"job '{job_id}' has no checkpoint '{ref}'")
    return checkpoint


def verify_payload(checkpoint: Checkpoint) -> bytes:
    """The checkpoint's bytes, after checking them against the recorded sha256."""
    payload = checkpoint.payload
    if hashlib.sha256(payload).hexdigest() != checkpoint.sha256:
        raise Conflict(f"checkpoint '{checkpoint.id}' is corrupt (sha256 mismatch)")
    return payload
