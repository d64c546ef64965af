"""The queue as workers see it: claim a job, heartbeat it, write its progress, finish or release it.

A claim is atomic: on PostgreSQL ``SELECT ... FOR UPDATE SKIP LOCKED``, on SQLite the write lock that
``BEGIN IMMEDIATE`` takes. Each claim gets a fresh ``lease_token``; every later write checks it, so a
worker that lost its claim cannot touch the job (``LeaseLost``).
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import timedelta
from typing import Any

from sqlalchemy import delete, insert, select, update
from sqlalchemy.orm import Session

from rltrain_service.db.engine import Database
from rltrain_service.db.models import CHECKPOINTS, JOBS, Checkpoint, Group, Job, utcnow
from rltrain_service.jobs.capacity import NOW, Fit, Verdict
from rltrain_service.jobs.checkpoint_store import CheckpointStore
from rltrain_service.jobs.events import NewEvent, append_events, supersede_metrics_after
from rltrain_service.jobs.status import JobStatus, change_status
from rltrain_service.jobs.views import checkpoint_public


def new_write_id() -> str:
    """The id of one logical write of a worker (a metrics batch, a checkpoint, the end of an attempt),
    stored in ``jobs.last_write_id`` by the transaction that makes it. A retry after a commit whose
    answer was lost (the connection dropped as it committed) finds its id there and writes nothing again."""
    return secrets.token_hex(8)


class LeaseLost(Exception):
    """The job is no longer this worker's: it was released, re-claimed, or deleted."""


@dataclass(frozen=True)
class Claim:
    job_id: str
    lease_token: str
    attempt: int
    #: Jobs of the same packed group claimed with this one, to train together with it.
    packed: tuple[Claim, ...] = ()


def requeue_expired_leases(db: Database, max_attempts: int) -> list[str]:
    """Give jobs whose worker stopped heartbeating back to the queue; fail those out of attempts; end those
    whose owner asked for a cancel or a pause as that.

    Returns the ids it moved. Safe to call from every worker: each job moves once, in one transaction.
    """
    moved = []
    with db.write() as session:
        expired = session.scalars(
            select(Job)
            .where(Job.status == JobStatus.RUNNING, Job.lease_expires_at < utcnow())
            .order_by(Job.pk)
            .limit(100)
            .with_for_update(skip_locked=True)
        ).all()
        for job in expired:
            note = NewEvent("log", {"level": "warning", "message": f"lease of worker {job.worker_id} expired"})
            if job.cancel_requested:  # its owner asked for it to stop: it must not start again
                change_status(session, job, JobStatus.CANCELLED, events_before=[note])
            elif job.pause_requested:  # paused at its latest checkpoint; a resume continues from there
                change_status(session, job, JobStatus.PAUSED, events_before=[note])
            elif job.attempts >= max_attempts:
                change_status(session, job, JobStatus.FAILED, error_code="worker_lost",
                              error_message=f"the worker stopped heartbeating on each of {job.attempts} attempts",
                              events_before=[note])
            else:
                change_status(session, job, JobStatus.QUEUED, events_before=[note])
            moved.append(job.id)
    return moved


#: How many of the queue's first jobs a claim looks through for one that its executor can place now.
CLAIM_SCAN = 32

#: Whether an executor can place a job (given its stored spec) now, later, or never (with why).
Placement = Callable[[dict[str, Any]], Verdict]


def claim_next_job(db: Database, worker_id: str, lease_seconds: float,
                   runtime: dict[str, Any] | None = None, placement: Placement | None = None) -> Claim | None:
    """Take the highest-priority, oldest queued job that ``placement`` says the executor can run now, or
    return None when there is none. ``runtime`` (what this worker trains with: library versions, device)
    is recorded on the job for its manifest.

    A job the executor cannot run now is passed over for the next (a smaller job runs while a larger one
    waits for room); one it can never run (no node has what it asks for) stays queued with the reason
    in ``queued_reason`` and a log event, written once.

    A job of a packed group (``groups.pack`` > 1) comes with up to ``pack - 1`` more of its group's
    queued jobs, each claimed as itself (its own lease, attempt and status), in ``Claim.packed``: the
    worker trains them together (``agents/packed.py``)."""
    with db.write() as session:
        job = _first_placeable(session, placement)
        if job is None:
            return None
        claim = _claim(session, job, worker_id, lease_seconds, runtime)
        if job.group_id is None:
            return claim
        pack = session.scalar(select(Group.pack).where(Group.id == job.group_id)) or 1
        if pack <= 1:
            return claim
        packed = tuple(_claim_siblings(session, job.group_id, pack - 1, worker_id, lease_seconds, runtime,
                                       partners=[job.id], also=[job]))
        return replace(claim, packed=packed)


def _first_placeable(session: Session, placement: Placement | None) -> Job | None:
    queued = (select(Job).where(Job.status == JobStatus.QUEUED).order_by(Job.priority.desc(), Job.pk)
              .with_for_update(skip_locked=True))
    if placement is None:
        return session.scalars(queued.limit(1)).first()
    # Read the candidates unlocked and lock only the one taken, so that concurrent claimers on
    # PostgreSQL skip just that row, not the whole scan.
    candidates = session.execute(
        select(Job.pk, Job.id, Job.spec, Job.queued_reason).where(Job.status == JobStatus.QUEUED)
        .order_by(Job.priority.desc(), Job.pk).limit(CLAIM_SCAN)).all()
    for pk, job_id, spec, reason in candidates:
        try:
            verdict = placement(spec)
        except Exception:  # a spec this service cannot size (its agent no longer installed): claim it, so
            verdict = NOW  # that its attempt records why it fails, rather than leave it blocking the queue
        if verdict.fit is Fit.NOW:
            job = session.scalars(queued.where(Job.pk == pk)).first()
            if job is not None:
                return job
        elif verdict.fit is Fit.NEVER and verdict.reason != reason:
            session.execute(update(JOBS).where(Job.pk == pk, Job.status == JobStatus.QUEUED)
                            .values(queued_reason=verdict.reason))
            append_events(session, job_id, [NewEvent("log", {"level": "warning",
                                                             "message": f"waiting: {verdict.reason}"})])
    return None


def claim_more_of_group(db: Database, group_id: str, n: int, worker_id: str, lease_seconds: float,
                        runtime: dict[str, Any] | None, partners: list[str]) -> list[Claim]:
    """Up to ``n`` more queued jobs of a packed group, for a worker whose pack has room again (a seed of
    it has finished): each claimed as itself, its manifest naming ``partners``, the jobs it joins."""
    if n <= 0:
        return []
    with db.write() as session:
        return _claim_siblings(session, group_id, n, worker_id, lease_seconds, runtime, partners=partners)


def _claim_siblings(session: Session, group_id: str, n: int, worker_id: str, lease_seconds: float,
                    runtime: dict[str, Any] | None, partners: list[str], also: list[Job] | None = None) -> list[Claim]:
    siblings = list(session.scalars(
        select(Job)
        .where(Job.group_id == group_id, Job.status == JobStatus.QUEUED)
        .order_by(Job.pk)
        .limit(n)
        .with_for_update(skip_locked=True)
    ).all())
    claims = [_claim(session, sibling, worker_id, lease_seconds, runtime) for sibling in siblings]
    if runtime is not None and siblings:  # each job's manifest says which others it trained with
        together = [*(also or []), *siblings]
        ids = [*partners, *(s.id for s in siblings)]
        for member in together:
            member.runtime = {**runtime, "packed_with": [other for other in ids if other != member.id]}
    return claims


def _claim(session: Session, job: Job, worker_id: str, lease_seconds: float,
           runtime: dict[str, Any] | None) -> Claim:
    now = utcnow()
    job.attempts += 1
    job.worker_id = worker_id
    job.lease_token = secrets.token_hex(16)
    job.lease_expires_at = now + timedelta(seconds=lease_seconds)
    job.heartbeat_at = now
    job.queued_reason = None
    job.started_at = job.started_at or now
    if runtime is not None:
        job.runtime = runtime
    change_status(session, job, JobStatus.RUNNING)
    return Claim(job.id, job.lease_token, job.attempts)


def _held_by(claim: Claim) -> tuple[Any, ...]:
    """The WHERE clause that matches the job's row only while ``claim`` holds it."""
    return Job.id == claim.job_id, Job.lease_token == claim.lease_token, Job.status == JobStatus.RUNNING


def _held_job(session: Session, claim: Claim) -> Job:
    job = session.scalars(select(Job).where(*_held_by(claim)).with_for_update()).first()
    if job is None:
        raise LeaseLost(claim.job_id)
    return job


def load_claimed_job(db: Database, claim: Claim) -> Job:
    with db.read() as session:
        job = session.scalar(select(Job).where(Job.id == claim.job_id))
    if job is None or job.lease_token != claim.lease_token:
        raise LeaseLost(claim.job_id)
    return job


def record_runtime(db: Database, claim: Claim, extra: dict[str, Any]) -> None:
    """Add to where the held job trains (``jobs.runtime``, shown in its manifest): the node, say, once an
    executor has placed it."""
    with db.write() as session:
        job = _held_job(session, claim)
        job.runtime = {**(job.runtime or {}), **extra}


@dataclass(frozen=True)
class HeartbeatReply:
    cancel_requested: bool
    pause_requested: bool


def heartbeat(db: Database, claim: Claim, lease_seconds: float, running_seconds: float | None = None) -> HeartbeatReply:
    """Extend the lease (and record the job's training time so far); say what the job's owner asked for."""
    now = utcnow()
    values: dict[str, Any] = {"heartbeat_at": now, "lease_expires_at": now + timedelta(seconds=lease_seconds)}
    if running_seconds is not None:
        values["running_seconds"] = running_seconds
    with db.write() as session:
        # One statement checks the lease, extends it and reads the owner's requests (two a second per
        # running job: no ORM load of the row).
        row = session.execute(
            _update_held(claim).values(**values)
            .returning(Job.cancel_requested, Job.pause_requested)
        ).first()
        if row is None:
            raise LeaseLost(claim.job_id)
        return HeartbeatReply(bool(row[0]), bool(row[1]))


def _update_held(claim: Claim) -> Any:
    """UPDATE of the job's row that matches only while ``claim`` holds it."""
    return update(JOBS).where(*_held_by(claim))


def _check_held(session: Session, claim: Claim) -> None:
    """Raise LeaseLost unless ``claim`` still holds the job; lock its row until the transaction ends."""
    if session.execute(select(Job.pk).where(*_held_by(claim)).with_for_update()).first() is None:
        raise LeaseLost(claim.job_id)


@dataclass(frozen=True)
class NewCheckpoint:
    """A checkpoint to store, with the events written before it (its own event follows them)."""

    kind: str  # periodic | best | final
    timestep: int
    episode: int
    eval_return: float | None
    payload: bytes
    keep_last: int
    pending: list[NewEvent] = field(default_factory=list)
    write_id: str = field(default_factory=lambda: new_write_id())


@dataclass(frozen=True)
class ProgressUpdate:
    """What a worker writes at each metrics flush: the new events, the job's counters and results, and a
    ``best`` checkpoint that waited for the flush (stored before the events)."""

    events: list[NewEvent]
    timesteps: int
    episodes: int
    steps_per_second: float | None = None
    result: dict[str, Any] = field(default_factory=dict)
    checkpoint: NewCheckpoint | None = None
    write_id: str = field(default_factory=lambda: new_write_id())


def record_progress(db: Database, store: CheckpointStore, claim: Claim, progress: ProgressUpdate) -> None:
    """Write a batch of events and the job's progress in one transaction (once, however often retried)."""
    with db.write() as session:
        # The progress UPDATE is also the lease check, and comes first: on PostgreSQL it locks the row.
        update_ = (_update_held(claim).where(Job.last_write_id.is_distinct_from(progress.write_id))
                   .values(**_progress_values(progress), last_write_id=progress.write_id))
        if session.execute(update_).rowcount != 1:  # type: ignore[attr-defined]
            if _already_written(session, claim.job_id, progress.write_id):
                return
            raise LeaseLost(claim.job_id)
        _write_events(session, store, claim.job_id, progress)


def _already_written(session: Session, job_id: str, write_id: str) -> bool:
    """Whether the job records ``write_id`` as its last write: an earlier try of this write committed."""
    return session.scalar(select(Job.last_write_id).where(Job.id == job_id)) == write_id


def _progress_values(progress: ProgressUpdate) -> dict[str, Any]:
    values: dict[str, Any] = {"progress_timesteps": progress.timesteps, "progress_episodes": progress.episodes,
                              "progress_updated_at": utcnow(), **progress.result}
    if progress.steps_per_second is not None:
        values["steps_per_second"] = progress.steps_per_second
    return values


def _write_events(session: Session, store: CheckpointStore, job_id: str, progress: ProgressUpdate) -> None:
    if progress.checkpoint is not None:
        _store_checkpoint(session, store, job_id, progress.checkpoint)
    append_events(session, job_id, progress.events)


def save_checkpoint(db: Database, store: CheckpointStore, claim: Claim,
                    checkpoint: NewCheckpoint) -> dict[str, Any] | None:
    """Store a checkpoint (with the metrics written before it) and prune old ones, atomically, once
    however often retried; return its public view (None: an earlier try stored it)."""
    with db.write() as session:
        _check_held(session, claim)
        if _already_written(session, claim.job_id, checkpoint.write_id):
            return None  # stored by a try whose commit's answer was lost
        session.execute(_update_held(claim).values(last_write_id=checkpoint.write_id))
        return _store_checkpoint(session, store, claim.job_id, checkpoint)


def _store_checkpoint(session: Session, store: CheckpointStore, job_id: str, new: NewCheckpoint) -> dict[str, Any]:
    """Kept: the ``keep_last`` newest periodic checkpoints, the newest best, and every final."""
    if new.kind in ("periodic", "best"):
        keep = new.keep_last if new.kind == "periodic" else 1
        # Before the new one is added: of the stored ones, all but the newest keep - 1 go.
        stale = list(session.scalars(
            select(Checkpoint.id).where(Checkpoint.job_id == job_id, Checkpoint.kind == new.kind)
            .order_by(Checkpoint.pk.desc()).offset(keep - 1)))
        if stale:
            store.delete(session, stale)
            session.execute(delete(CHECKPOINTS).where(Checkpoint.id.in_(stale)))
    row: dict[str, Any] = {
        "id": f"ckpt_{secrets.token_hex(8)}", "job_id": job_id, "kind": new.kind, "timestep": new.timestep,
        "episode": new.episode, "eval_return": new.eval_return, "sha256": hashlib.sha256(new.payload).hexdigest(),
        "size_bytes": len(new.payload), "created_at": utcnow(),
    }
    public = checkpoint_public(Checkpoint(**row))
    # The metrics written before it, then the checkpoint event, in one insert; the row records the
    # event's seq, which is where a job resumed from it picks its history up.
    row["event_seq"] = append_events(session, job_id, [*new.pending, NewEvent("checkpoint", public)])
    store.put(session, row["id"], new.payload)
    session.execute(insert(CHECKPOINTS), [row])
    return public


def finish_job(db: Database, store: CheckpointStore, claim: Claim, status: JobStatus, *,
               error_code: str | None = None, error_message: str | None = None,
               progress: ProgressUpdate | None = None, events_before: Sequence[NewEvent] = (),
               write_id: str | None = None) -> None:
    """Move the job to a terminal status (or paused, or back to queued), after its last ``progress``,
    with the status event last: one transaction, so followers get the last metrics and the end in one read."""
    with db.write() as session:
        try:
            job = _held_job(session, claim)
        except LeaseLost:
            if write_id is not None and _already_written(session, claim.job_id, write_id):
                return  # ended by a try whose commit's answer was lost
            raise
        job.last_write_id = write_id
        if progress is not None:
            for key, value in _progress_values(progress).items():
                setattr(job, key, value)
            _write_events(session, store, job.id, progress)
        change_status(session, job, status, error_code=error_code, error_message=error_message,
                      events_before=events_before)


def record_resume(db: Database, claim: Claim, seq: int, message: str, last_resume: dict[str, Any], *,
                  level: str = "info") -> int:
    """Record where this attempt resumes from: mark the metrics after ``seq`` (what earlier attempts wrote
    past that checkpoint) superseded, log ``message``, and set the job's ``last_resume``; return how many
    metrics were marked."""
    with db.write() as session:
        _check_held(session, claim)
        marked = supersede_metrics_after(session, claim.job_id, seq)
        session.execute(_update_held(claim).values(last_resume=last_resume))
        append_events(session, claim.job_id, [NewEvent("log", {
            "level": level, "message": message, "superseded_after_seq": seq, "superseded_metrics": marked})])
        return int(marked)


def add_log(db: Database, job_id: str, level: str, message: str) -> None:
    with db.write() as session:
        append_events(session, job_id, [NewEvent("log", {"level": level, "message": message[:4000]})])
