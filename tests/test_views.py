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
from tests.factories import add_job, job_states, set_columns

STALE_AFTER = 30.0


def _both(db: Database, job_id: str, owner: str | None = "local") -> tuple[dict, dict]:
    return (job_public(store.get_job(db, job_id, owner), STALE_AFTER),
            job_public(store.read_job(db, job_id, owner), STALE_AFTER))


def test_the_core_row_gives_the_same_view_as_the_orm_object_in_every_state(db: Database):
    now = utcnow()
    states = job_states(now)
    for name, values in states.items():
        job = add_job(db, seed=len(name))
        if values:
            set_columns(db, job.id, **values)
        plain, row = _both(db, job.id)
        assert row == plain, name
    plain, row = _both(db, job.id, owner=None)
    assert row == plain
    # the stale worker is seen through the row too
    stale = add_job(db, seed=99)
    set_columns(db, stale.id, status="running", heartbeat_at=now - timedelta(seconds=60))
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
