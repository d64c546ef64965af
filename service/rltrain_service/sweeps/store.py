"""What the API does with sweeps: store one, read it with its trials, list, cancel.

The trials are created by the scheduler (``sweeps/scheduler.py``), each one in the same transaction as
its group of seeds.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Sweep, SweepTrial, utcnow
from rltrain_service.errors import Conflict, NotFound
from rltrain_service.groups import store as group_store
from rltrain_service.jobs import store as job_store
from rltrain_service.jobs.status import TERMINAL
from rltrain_service.spec import SweepCreate

RUNNING, FINISHED, CANCELLED = "running", "finished", "cancelled"


def create_sweep(db: Database, request: SweepCreate, owner: str,
                 idempotency_key: str | None = None, per_minute: int | None = None) -> tuple[Sweep, bool]:
    """Store a new running sweep; returns (sweep, created). A retry with the same Idempotency-Key gets the
    sweep the first request created (409 if its body differs). The sweep is one submission against
    ``per_minute`` (its trials' groups are not)."""
    if idempotency_key is not None:
        existing = find_idempotent(db, owner, idempotency_key, request)
        if existing is not None:
            return existing, False
    sweep = Sweep(id=job_store.new_id("swp"), owner=owner, name=request.name, created_at=utcnow(), status=RUNNING,
                  request=request.model_dump(mode="json"), idempotency_key=idempotency_key,
                  request_fingerprint=job_store.fingerprint(request) if idempotency_key else None)
    try:
        with db.write() as session:
            session.add(sweep)
            session.flush()
            job_store.admit(session, owner, 0, per_minute=per_minute, max_active=None)
    except IntegrityError:
        existing = find_idempotent(db, owner, idempotency_key, request) if idempotency_key else None
        if existing is None:
            raise
        return existing, False
    return sweep, True


def find_idempotent(db: Database, owner: str, key: str, request: SweepCreate) -> Sweep | None:
    return job_store.find_idempotent_row(db, Sweep, owner, key, request)


def get_sweep(db: Database, sweep_id: str, owner: str | None = None) -> Sweep:
    with db.read() as session:
        sweep = session.scalar(select(Sweep).where(Sweep.id == sweep_id))
    if sweep is None or (owner is not None and sweep.owner != owner):
        raise NotFound(f"sweep '{sweep_id}' not found")
    return sweep


def sweep_trials(db: Database, sweep_id: str) -> list[SweepTrial]:
    with db.read() as session:
        return list(session.scalars(select(SweepTrial).where(SweepTrial.sweep_id == sweep_id)
                                    .order_by(SweepTrial.number)))


def running_sweeps(db: Database) -> list[Sweep]:
    with db.read() as session:
        return list(session.scalars(select(Sweep).where(Sweep.status == RUNNING).order_by(Sweep.pk)))


def list_sweeps(db: Database, owner: str, limit: int, cursor: str | None) -> tuple[list[Sweep], str | None]:
    return job_store.newest_first(db, Sweep, select(Sweep).where(Sweep.owner == owner), limit, cursor)


def cancel_sweep(db: Database, sweep_id: str, owner: str, stale_after_seconds: float) -> Sweep:
    """Stop the sweep: no more trials, and every unfinished job of its running trials cancelled."""
    sweep = get_sweep(db, sweep_id, owner)
    if sweep.status != RUNNING:
        raise Conflict(f"sweep '{sweep_id}' is already {sweep.status}", detail={"status": sweep.status})
    with db.write() as session:
        row = session.scalars(select(Sweep).where(Sweep.id == sweep_id).with_for_update()).one()
        row.status, row.finished_at = CANCELLED, utcnow()
    for trial in sweep_trials(db, sweep_id):
        if trial.state == "running" and trial.group_id is not None:
            for job in group_store.group_jobs(db, trial.group_id):
                if job.status not in TERMINAL:
                    try:
                        job_store.request_cancel(db, job.id, owner, stale_after_seconds)
                    except Conflict:
                        pass  # it finished meanwhile
    return get_sweep(db, sweep_id)
