"""A job's event log: status changes, metrics, checkpoints and log lines, in one strictly increasing
``seq`` per job. Sequence numbers come from ``jobs.last_seq``, bumped in the same transaction that
inserts the events, so concurrent writers (API, worker) never share or skip a number."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from pydantic_core import to_jsonable_python
from sqlalchemy import bindparam, insert, select, update
from sqlalchemy import inspect as sa_inspect
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import set_committed_value

from rltrain_service.db import raw_sqlite
from rltrain_service.db.engine import APPENDED_EVENTS
from rltrain_service.db.models import EVENTS, JOBS, Event, Job, utcnow
from rltrain_service.jobs import metric_chunks


@dataclass(frozen=True)
class NewEvent:
    type: str
    data: dict[str, Any]
    kind: str | None = None
    timestep: int | None = None
    episode: int | None = None
    time: datetime | None = None


# Built once: building a statement costs more CPU than running it, and these run inside write transactions
# (on SQLite, while every other writer of the process waits its turn).
_BUMP_LAST_SEQ = (update(JOBS).where(JOBS.c.id == bindparam("job_id"))
                  .values(last_seq=JOBS.c.last_seq + bindparam("n")).returning(JOBS.c.last_seq))


def append_events(session: Session, job_id: str, events: list[NewEvent]) -> int:
    """Insert events with the job's next sequence numbers; return the last one."""
    if not events:
        return 0
    last = session.execute(_BUMP_LAST_SEQ, {"job_id": job_id, "n": len(events)}).scalar_one()
    for held in session.identity_map.values():  # a loaded Job of this session reads the new value
        if isinstance(held, Job) and held.id == job_id:
            set_committed_value(held, "last_seq", last)
    _insert(session, job_id, last - len(events) + 1, events)
    return last


def append_first_events(session: Session, job: Job, events: list[NewEvent]) -> None:
    """A new job's first events, numbered from 1: the job (a new ``Job``, not in any session) is inserted
    with its ``last_seq`` already counting them, so no UPDATE is needed (``append_events`` for every later
    one). The job's row goes in by ``insert_new_job``; ``job`` stays a plain object outside the session."""
    job.last_seq = len(events)
    insert_new_job(session, job)
    _insert(session, job.id, 1, events)


# (attribute, column) of every mapped column of Job, and the insert of one row, built once.
_JOB_COLUMNS = [(attr.key, attr.columns[0].key) for attr in sa_inspect(Job).column_attrs]
_INSERT_JOB = insert(JOBS).returning(JOBS.c.pk)
_INSERT_EVENTS = insert(EVENTS)
#: The columns ``_insert`` gives every event row.
_EVENT_KEYS = ("job_id", "seq", "type", "kind", "timestep", "episode", "time", "data")


def insert_new_job(session: Session, job: Job) -> None:
    """Insert a new job's row from the attributes set on ``job`` (those left unset take their column's
    default, as in the ORM's insert) and set its ``pk``, in one Core statement (on SQLite run on the sqlite3
    connection itself: db/raw_sqlite.py): 140-210 us a job on
    SQLite where the ORM's unit of work (``insert_new_job_plain``, the readable reference) took 370-410 us
    (docs/benchmarks.md, twentieth session). ``tests/test_job_insert.py`` holds the two equal."""
    values = job.__dict__
    given = {column: values[attr] for attr, column in _JOB_COLUMNS if attr in values}
    job.pk = raw_sqlite.scalar(session, _INSERT_JOB, given, column_keys=tuple(given))


def insert_new_job_plain(session: Session, job: Job) -> None:
    """``insert_new_job`` through the ORM: ``job`` joins the session and is flushed."""
    session.add(job)
    session.flush()


def _insert(session: Session, job_id: str, first: int, events: list[NewEvent]) -> None:
    now = utcnow()
    # One executemany of plain rows: the ORM's unit of work would cost ~10x more per event, and workers
    # write events from the training thread.
    rows = [{"job_id": job_id, "seq": first + i, "type": e.type, "kind": e.kind, "timestep": e.timestep,
             "episode": e.episode, "time": e.time or now, "data": to_jsonable_python(e.data)}
            for i, e in enumerate(events)]
    raw_sqlite.execute_many(session, _INSERT_EVENTS, rows, _EVENT_KEYS)
    # The charts' copy of the metrics, in the same transaction (jobs/metric_chunks.py).
    metric_chunks.append(session, job_id, metric_chunks.group_points(
        (row["seq"], row["kind"], row["timestep"], row["data"].get("values", {}))
        for row in rows if row["type"] == "metric"))
    session.info.setdefault(APPENDED_EVENTS, {})[job_id] = first + len(events) - 1  # for Database.on_commit


def supersede_metrics_after(session: Session, job_id: str, seq: int) -> int:
    """Mark the job's metrics after ``seq`` superseded (what an earlier attempt wrote past the checkpoint
    the job resumes from) and take them out of its charts' series; return how many were marked."""
    marked = session.execute(
        update(EVENTS)
        .where(EVENTS.c.job_id == job_id, EVENTS.c.type == "metric", EVENTS.c.seq > seq,
               EVENTS.c.superseded.is_(False))
        .values(superseded=True)
    ).rowcount  # type: ignore[attr-defined]
    metric_chunks.supersede_after(session, job_id, seq)
    return int(marked)


def metric_public(event: Event) -> dict[str, Any]:
    metric = {
        "seq": event.seq,
        "kind": event.kind,
        "timestep": event.timestep,
        "episode": event.episode,
        "values": event.data["values"],
        "time": event.time,
    }
    if event.superseded:
        metric["superseded"] = True
    return metric


def event_public(event: Event) -> dict[str, Any]:
    """The WebSocket message for one stored event."""
    data = metric_public(event) if event.type == "metric" else event.data
    return {"seq": event.seq, "type": event.type, "job_id": event.job_id, "time": event.time, "data": data}


def events_after(session: Session, job_id: str, after: int, limit: int, type_: str | None = None,
                 kind: str | None = None, include_superseded: bool = False) -> list[Event]:
    """The job's events after ``after``, in seq order; superseded metrics (what a lost attempt wrote past
    the checkpoint the job resumed from) only when asked for."""
    query = select(Event).where(Event.job_id == job_id, Event.seq > after)
    if not include_superseded:
        query = query.where(Event.superseded.is_(False))
    if type_ is not None:
        query = query.where(Event.type == type_)
    if kind is not None:
        query = query.where(Event.kind == kind)
    return list(session.scalars(query.order_by(Event.seq).limit(limit)))
