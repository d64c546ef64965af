"""What the API does with groups: create one job per seed in one transaction, read, list, act on all.

A group is one job spec and a list of seeds. Each seed's job is an ordinary job (own status, checkpoints,
resume, events) with ``group_id`` set; the group's status is the count of its jobs' statuses.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Group, Job, utcnow
from rltrain_service.errors import Conflict, NotFound
from rltrain_service.jobs import store as job_store
from rltrain_service.jobs.status import TERMINAL, JobStatus
from rltrain_service.spec import GroupCreate, JobSpec

# The group's state, from its jobs' statuses: the first that applies.
STATES = ("running", "queued", "paused", "finished")


def create_group(db: Database, request: GroupCreate, specs: list[JobSpec], *, owner: str,
                 idempotency_key: str | None = None, max_active: int | None = None,
                 per_minute: int | None = None,
                 also: Callable[[Session, Group], None] | None = None) -> tuple[Group, list[Job], bool]:
    """Store the group and one queued job per resolved spec, all or nothing; returns (group, jobs, created).
    The N jobs count as N against the owner's active-job limit, the group as one submission against
    ``per_minute``. ``also`` writes more in the same transaction (a sweep's trial row)."""
    if idempotency_key is not None:
        existing = find_idempotent(db, owner, idempotency_key, request)
        if existing is not None:
            return existing, group_jobs(db, existing.id), False
    shared = specs[0].model_dump(mode="json")
    shared.pop("seed")
    group = Group(id=job_store.new_id("grp"), owner=owner, name=request.job.name, created_at=utcnow(), spec=shared,
                  seeds=[spec.seed for spec in specs], pack=request.pack, idempotency_key=idempotency_key,
                  request_fingerprint=job_store.fingerprint(request) if idempotency_key else None)
    jobs = [job_store.new_job_row(spec, owner=owner) for spec in specs]
    try:
        with db.write() as session:
            session.add(group)
            session.flush()
            for job in jobs:
                job.group_id = group.id
                job_store.add_queued(session, job)
            if also is not None:
                also(session, group)
                session.flush()
            job_store.admit(session, owner, len(specs), per_minute=per_minute, max_active=max_active)
    except IntegrityError:
        if idempotency_key is None:
            raise
        existing = find_idempotent(db, owner, idempotency_key, request)
        if existing is None:
            raise
        return existing, group_jobs(db, existing.id), False
    return group, jobs, True


def find_idempotent(db: Database, owner: str, key: str, request: GroupCreate) -> Group | None:
    return job_store.find_idempotent_row(db, Group, owner, key, request)


def get_group(db: Database, group_id: str, owner: str | None = None) -> Group:
    with db.read() as session:
        group = session.scalar(select(Group).where(Group.id == group_id))
    if group is None or (owner is not None and group.owner != owner):
        raise NotFound(f"group '{group_id}' not found")
    return group


def group_jobs(db: Database, group_id: str) -> list[Job]:
    """The group's jobs, in the order of its seeds."""
    with db.read() as session:
        return list(session.scalars(select(Job).where(Job.group_id == group_id).order_by(Job.pk)))


def list_groups(db: Database, owner: str, limit: int, cursor: str | None) -> tuple[list[Group], str | None]:
    return job_store.newest_first(db, Group, select(Group).where(Group.owner == owner), limit, cursor)


def status_counts(jobs: list[Job]) -> dict[str, int]:
    counts = Counter(job.status for job in jobs)
    return {status.value: counts.get(status.value, 0) for status in JobStatus}


def state(jobs: list[Job]) -> str:
    counts = status_counts(jobs)
    for name in STATES[:-1]:
        if counts[name]:
            return name
    return "finished"


def act_on_all(db: Database, group_id: str, owner: str, action: str,
               stale_after_seconds: float) -> tuple[Group, list[Job]]:
    """``cancel``, ``pause`` or ``resume`` every job of the group that it applies to (a cancel: each
    unfinished one; a pause: each queued or running one; a resume: each paused one, or one whose pause
    has not landed yet). 409 when it applies to none."""
    group = get_group(db, group_id, owner)
    act: dict[str, Callable[[Job], Any]] = {
        "cancel": lambda job: job_store.request_cancel(db, job.id, owner, stale_after_seconds),
        "pause": lambda job: job_store.request_pause(db, job.id, owner),
        "resume": lambda job: job_store.resume(db, job.id, owner),
    }
    applies: dict[str, Callable[[Job], bool]] = {
        "cancel": lambda job: job.status not in TERMINAL,
        "pause": lambda job: job.status in (JobStatus.QUEUED, JobStatus.RUNNING) and not job.pause_requested,
        "resume": lambda job: job.status == JobStatus.PAUSED or (job.status == JobStatus.RUNNING
                                                                  and job.pause_requested),
    }
    targets = [job for job in group_jobs(db, group_id) if applies[action](job)]
    if not targets:
        done = {"cancel": "cancelled", "pause": "paused", "resume": "resumed"}[action]
        raise Conflict(f"no job of group '{group_id}' can be {done} now",
                       detail={"status": status_counts(group_jobs(db, group_id))})
    for job in targets:
        try:
            act[action](job)
        except Conflict:  # it finished (or changed) since it was read: nothing left to do for it
            continue
    return group, group_jobs(db, group_id)
