"""db/raw_sqlite.py: Core statements run on SQLite's own connection against the same statements run through
SQLAlchemy (``PLAIN``, the readable reference): the same bytes stored, column by column, for a submission
and for a worker's batch of metrics; the SQLAlchemy errors callers catch; pending ORM objects flushed
first; statements it cannot run refused when built."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime

import pytest
from sqlalchemy import insert, select
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError

from rltrain_service.db import raw_sqlite
from rltrain_service.db.engine import Database
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.db.models import JOBS, Group
from rltrain_service.jobs import budget, events, store
from rltrain_service.jobs.events import NewEvent, append_events
from rltrain_service.jobs.resolve import resolve_job
from rltrain_service.settings import Settings
from rltrain_service.spec import JobCreate

from .factories import gridworld_spec

# A whole second: SQLite stores datetimes as text, and a format that dropped zero microseconds would
# still read back equal through SQLAlchemy while comparing differently in SQL (the budget's window).
FIXED_NOW = datetime(2026, 12, 21, 1, 2, 3, tzinfo=UTC)


@pytest.fixture
def sqlite_db(tmp_path) -> tuple[Database, str]:
    url = f"sqlite:///{tmp_path / 'rltrain.db'}"
    upgrade_to_head(url)
    return Database(url), make_url(url).database


@pytest.fixture
def fixed_clock(monkeypatch):
    for module in (store, events, budget):
        monkeypatch.setattr(module, "utcnow", lambda: FIXED_NOW)


def _stored(path: str, table: str, where: str, *args: object, leave_out: tuple[str, ...],
            order: str = "pk") -> list[dict]:
    """Rows as SQLite holds them: each value with its storage class (``typeof``), nothing converted."""
    connection = sqlite3.connect(path)
    try:
        columns = [row[1] for row in connection.execute(f"PRAGMA table_info({table})")]
        kept = [c for c in columns if c not in leave_out]
        select_list = ", ".join(f"{c}, typeof({c})" for c in kept)
        rows = connection.execute(f"SELECT {select_list} FROM {table} WHERE {where} ORDER BY {order}", args).fetchall()
    finally:
        connection.close()
    return [{c: (row[2 * i], row[2 * i + 1]) for i, c in enumerate(kept)} for row in rows]


def _both_ways(monkeypatch, run):
    """``run()`` on the raw path, then on the plain path; their results."""
    results = []
    for plain in (False, True):
        monkeypatch.setattr(raw_sqlite, "PLAIN", plain)
        results.append(run())
    return results


def test_a_submission_stores_the_same_bytes_raw_and_plain(sqlite_db, fixed_clock, monkeypatch):
    db, path = sqlite_db
    request = JobCreate.model_validate(gridworld_spec(seed=3, tags=["x"], name="twin"))
    spec = resolve_job(request, Settings())

    def submit() -> str:
        job, created = store.create_job(db, request, spec, owner="erin", max_active=10, per_minute=10)
        assert created
        return job.id

    raw_id, plain_id = _both_ways(monkeypatch, submit)
    raw_job, plain_job = (_stored(path, "jobs", "id = ?", job_id, leave_out=("pk", "id"))
                          for job_id in (raw_id, plain_id))
    assert raw_job == plain_job and raw_job[0]["created_at"] == ("2026-12-21 01:02:03.000000", "text")
    assert raw_job[0]["spec"][1] == "text" and '"seed": 3' in raw_job[0]["spec"][0]
    raw_events, plain_events = (_stored(path, "events", "job_id = ?", job_id, leave_out=("pk", "job_id"))
                                for job_id in (raw_id, plain_id))
    assert raw_events == plain_events and len(raw_events) == 1
    assert raw_events[0]["superseded"] == (0, "integer")  # the column's Python default, as SQLAlchemy sends it
    raw_place, plain_place = _stored(path, "submissions", "owner = ?", "erin", leave_out=("pk",))
    assert raw_place == plain_place == {"owner": ("erin", "text"), "at": ("2026-12-21 01:02:03.000000", "text")}


def test_the_budget_and_the_active_limit_count_the_same_raw_and_plain(sqlite_db, monkeypatch):
    from rltrain_service.errors import RateLimited

    db, _ = sqlite_db
    request = JobCreate.model_validate(gridworld_spec())
    spec = resolve_job(request, Settings())
    for plain, owner in ((False, "raw"), (True, "plain")):
        monkeypatch.setattr(raw_sqlite, "PLAIN", plain)
        store.create_job(db, request, spec, owner=owner, max_active=2, per_minute=3)
        store.create_job(db, request, spec, owner=owner, max_active=2, per_minute=3)
        with pytest.raises(RateLimited, match="limit of 2"):
            store.create_job(db, request, spec, owner=owner, max_active=2, per_minute=3)
        with pytest.raises(RateLimited, match="more than 2 submissions in a minute"):
            store.create_job(db, request, spec, owner=owner, max_active=5, per_minute=2)
        with db.read() as session:
            assert store.active_jobs(session, owner) == 2


def test_a_workers_metrics_store_the_same_bytes_raw_and_plain(sqlite_db, fixed_clock, monkeypatch):
    db, path = sqlite_db
    request = JobCreate.model_validate(gridworld_spec())
    spec = resolve_job(request, Settings())
    at = datetime(2026, 12, 21, 1, 2, 3, 456789, tzinfo=UTC)
    batch = [NewEvent("metric", {"values": {"episode_return": 1.5 * i, "length": i}}, kind="train",
                      timestep=100 * i, episode=i, time=at) for i in range(1, 6)]
    batch.append(NewEvent("log", {"message": "ünïcode"}))

    def write_batch() -> str:
        job, _ = store.create_job(db, request, spec, owner="erin")
        with db.write() as session:
            append_events(session, job.id, batch[:3])
            append_events(session, job.id, batch[3:])
        return job.id

    raw_id, plain_id = _both_ways(monkeypatch, write_batch)
    raw_rows, plain_rows = (_stored(path, "events", "job_id = ? AND type != 'status'", job_id,
                                    leave_out=("pk", "job_id")) for job_id in (raw_id, plain_id))
    assert raw_rows == plain_rows and [row["seq"][0] for row in raw_rows] == [2, 3, 4, 5, 6, 7]
    assert raw_rows[0]["time"] == ("2026-12-21 01:02:03.456789", "text")
    assert raw_rows[-1]["time"] == ("2026-12-21 01:02:03.000000", "text")  # the log line's: now, when written
    raw_chunks, plain_chunks = (_stored(path, "metric_chunks", "job_id = ?", job_id, leave_out=("job_id",),
                                        order="kind, name, first_seq")
                                for job_id in (raw_id, plain_id))
    assert raw_chunks == plain_chunks and raw_chunks


def test_a_unique_violation_on_the_raw_path_is_sqlalchemys_integrity_error(sqlite_db):
    """What callers catch (an Idempotency-Key race in ``store.create_job``) is the same on both paths."""
    db, path = sqlite_db
    request = JobCreate.model_validate(gridworld_spec())
    job, _ = store.create_job(db, request, resolve_job(request, Settings()), owner="erin")
    twin = {**_stored(path, "jobs", "id = ?", job.id, leave_out=("pk",))[0]}
    values = {column: value for column, (value, _) in twin.items() if column in
              ("id", "status", "agent", "env", "priority", "created_at", "attempts", "cancel_requested",
               "progress_timesteps", "progress_episodes", "solved", "last_seq", "owner", "spec")}
    values["spec"], values["created_at"] = {}, FIXED_NOW
    with pytest.raises(IntegrityError) as raised, db.write() as session:
        raw_sqlite.scalar(session, events._INSERT_JOB, values, column_keys=tuple(values))
    assert isinstance(raised.value.orig, sqlite3.IntegrityError) and "UNIQUE" in str(raised.value.orig)
    assert len(_stored(path, "jobs", "1", leave_out=())) == 1


def test_pending_orm_objects_are_flushed_before_a_raw_statement(sqlite_db):
    """A new group added to the session, then a job that refers to it (a foreign key SQLite checks): the
    raw statement runs after the group's INSERT, as SQLAlchemy's own execute would (autoflush)."""
    db, path = sqlite_db
    request = JobCreate.model_validate(gridworld_spec())
    spec = resolve_job(request, Settings())
    job = store.new_job_row(spec, owner="erin")
    job.group_id, job.last_seq = "grp_pending", 0
    with db.write() as session:
        session.add(Group(id="grp_pending", owner="erin", name=None, created_at=FIXED_NOW, spec={}, seeds=[0],
                          pack=1))
        events.insert_new_job(session, job)
    assert _stored(path, "jobs", "id = ?", job.id, leave_out=())[0]["group_id"] == ("grp_pending", "text")


def test_a_statement_it_cannot_run_is_refused_when_built(sqlite_db):
    db, _ = sqlite_db
    expanding = select(JOBS.c.pk).where(JOBS.c.status.in_(["queued", "running"]))
    with pytest.raises(ValueError, match="expanding"):
        raw_sqlite.RawStatement(expanding, db.engine.dialect)
    with pytest.raises(ValueError, match="positional"):
        from sqlalchemy.dialects import postgresql
        raw_sqlite.RawStatement(insert(JOBS), postgresql.psycopg.dialect())


def test_a_listener_on_the_engines_statements_sees_every_statement(sqlite_db):
    """A tracer (OpenTelemetry's SQLAlchemy instrumentation listens to ``before_cursor_execute``) or a
    test's injected fault must see the submission's statements: while one listens, they go through
    SQLAlchemy."""
    from sqlalchemy import event

    db, _ = sqlite_db
    request = JobCreate.model_validate(gridworld_spec())
    spec = resolve_job(request, Settings())
    seen: list[str] = []

    def listener(conn, cursor, statement, parameters, context, executemany):
        seen.append(statement.split(None, 3)[2] if statement.startswith("INSERT") else statement.split()[0])

    event.listen(db.engine, "before_cursor_execute", listener)
    try:
        store.create_job(db, request, spec, owner="erin", max_active=5, per_minute=5)
    finally:
        event.remove(db.engine, "before_cursor_execute", listener)
    assert {"jobs", "events", "submissions", "SELECT"} <= set(seen)
