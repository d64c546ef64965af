"""``store.read_job`` (a Core row of the columns ``job_public`` reads, for GET /jobs/{id}) against
``store.get_job`` (the ORM object, its plain version): the same public view of every kind of job, and the
same refusals."""

from __future__ import annotations

from datetime import timedelta

import pytest

from rltrain_service.db.engine import Database
from rltrain_service.db.models import Job, utcnow
from rltrain_service.errors import NotFound
from rltrain_service.jobs import store
from rltrain_service.jobs.views import JOB_PUBLIC_COLUMNS, job_public
from tests.factories import add_job

STALE_AFTER = 30.0


def _set(db: Database, job_id: str, **values) -> None:
    with db.write() as session:
        job = session.query(Job).filter_by(id=job_id).one()
        for name, value in values.items():
            setattr(job, name, value)


def _both(db: Database, job_id: str, owner: str | None = "local") -> tuple[dict, dict]:
    return (job_public(store.get_job(db, job_id, owner), STALE_AFTER),
            job_public(store.read_job(db, job_id, owner), STALE_AFTER))


def test_the_core_row_gives_the_same_view_as_the_orm_object_in_every_state(db: Database):
    now = utcnow()
    states = {
        "queued": {},
        "running, heartbeating": {"status": "running", "started_at": now - timedelta(seconds=5), "attempts": 1,
                                  "heartbeat_at": now, "progress_timesteps": 0, "progress_episodes": 7,
                                  "progress_updated_at": now, "steps_per_second": 120.5},
        "running, its worker gone": {"status": "running", "started_at": now - timedelta(seconds=90),
                                     "heartbeat_at": now - timedelta(seconds=60), "cancel_requested": True},
        "succeeded": {"status": "succeeded", "started_at": now - timedelta(seconds=9), "finished_at": now,
                      "last_eval_return": 0.9, "best_eval_return": 0.97, "solved": True,
                      "mean_return_last_100": 0.5, "running_seconds": 8.75,
                      "runtime": {"versions": {"rltrain": "9.9.9", "torch": "x"}, "device": "cpu",
                                  "packed_with": ["job_a"], "executor": "local", "node": "n1"}},
        "failed": {"status": "failed", "error_code": "training_error", "error_message": "it broke",
                   "finished_at": now},
        "paused, resumed once": {"status": "paused", "pause_requested": True,
                                 "last_resume": {"checkpoint_id": 3, "timestep": 40, "started_over": False},
                                 "queued_reason": "waiting for a node with 1 GPU"},
    }
    for name, values in states.items():
        job = add_job(db, seed=len(name))
        if values:
            _set(db, job.id, **values)
        plain, row = _both(db, job.id)
        assert row == plain, name
    plain, row = _both(db, job.id, owner=None)
    assert row == plain
    # the stale worker is seen through the row too
    stale = add_job(db, seed=99)
    _set(db, stale.id, status="running", heartbeat_at=now - timedelta(seconds=60))
    assert _both(db, stale.id)[1]["stale_since"] is not None


def test_the_core_row_refuses_what_the_orm_read_refuses(db: Database):
    job = add_job(db, owner="alice")
    for read in (store.get_job, store.read_job):
        with pytest.raises(NotFound, match="not found"):
            read(db, job.id, "bob")
        with pytest.raises(NotFound, match="not found"):
            read(db, "job_nosuchjob", "alice")
        assert read(db, job.id, "alice").id == job.id


def test_the_row_holds_every_column_the_view_reads():
    assert set(JOB_PUBLIC_COLUMNS) <= {c.name for c in Job.__table__.columns}
    assert len(set(JOB_PUBLIC_COLUMNS)) == len(JOB_PUBLIC_COLUMNS)
