"""A new job's row: ``insert_new_job`` (one Core statement, the fast path) against
``insert_new_job_plain`` (the ORM's unit of work, the readable reference), on SQLite and PostgreSQL: the
same stored row, column by column, and the same public view, for a lone job and a group's job with an
idempotency key."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from rltrain_service.db.models import JOBS, Group, Job, utcnow
from rltrain_service.jobs import store
from rltrain_service.jobs.events import insert_new_job, insert_new_job_plain
from rltrain_service.jobs.resolve import resolve_job
from rltrain_service.jobs.views import job_public
from rltrain_service.settings import Settings
from rltrain_service.spec import JobCreate

from .factories import gridworld_spec


def _row(db, job_id: str) -> dict:
    with db.read() as session:
        row = session.execute(select(JOBS).where(JOBS.c.id == job_id)).mappings().one()
    return {key: value for key, value in row.items() if key not in ("pk", "id")}


@pytest.mark.parametrize("in_group", [False, True])
def test_the_fast_insert_stores_what_the_orm_stores(db, in_group):
    request = JobCreate.model_validate(gridworld_spec(seed=7, tags=["a", "b"], name="twin"))
    spec = resolve_job(request, Settings())
    group_id = None
    if in_group:
        group_id = store.new_id("grp")
        with db.write() as session:
            session.add(Group(id=group_id, owner="alice", name=None, created_at=utcnow(), spec={}, seeds=[7], pack=1))
    jobs, created_at = [], utcnow()
    for insert in (insert_new_job_plain, insert_new_job):
        job = store.new_job_row(spec, owner="alice", idempotency_key=f"key-{insert.__name__}" if in_group else None,
                                fingerprint_="f" * 64 if in_group else None)
        job.group_id = group_id
        job.last_seq, job.created_at = 1, created_at
        with db.write() as session:
            insert(session, job)
        jobs.append(job)
    assert all(isinstance(job.pk, int) for job in jobs) and jobs[1].pk > jobs[0].pk  # set, as the ORM sets it
    with db.read() as session:
        assert [session.get(Job, job.pk).id for job in jobs] == [job.id for job in jobs]
    plain, fast = (_row(db, job.id) for job in jobs)
    plain.pop("idempotency_key"), fast.pop("idempotency_key")
    assert fast == plain
    assert fast["spec"]["seed"] == 7 and fast["owner"] == "alice" and fast["group_id"] == group_id
    views = [job_public(job, 30.0) for job in jobs]
    stored = [job_public(store.get_job(db, job.id), 30.0) for job in jobs]
    for view in (*views, *stored):
        view.pop("id")
    assert views[1] == views[0] == stored[0] == stored[1]
