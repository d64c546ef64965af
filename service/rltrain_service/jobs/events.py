"""A job's event log: status changes, metrics, checkpoints and log lines, in one strictly increasing
``seq`` per job. Sequence numbers come from ``jobs.last_seq``, bumped in the same transaction that
inserts the events, so concurrent writers (API, worker) never share or skip a number."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from pydantic_core import to_jsonable_python
from sqlalchemy import insert, select, update
from sqlalchemy.orm import Session

from rltrain_service.db.engine import APPENDED_EVENTS
from rltrain_service.db.models import EVENTS, Event, Job, utcnow
from rltrain_service.jobs import metric_chunks


@dataclass(frozen=True)
class NewEvent:
    type: str
    data: dict[str, Any]
    kind: str | None = None
    timestep: int | None = None
    episode: int | None = None
    time: datetime | None = None


def append_events(session: Session, job_id: str, events: list[NewEvent]) -> int:
    """Insert events with the job's next sequence numbers; return the last one."""
    if not events:
        return 0
    last = session.execute(
        update(Job).where(Job.id == job_id).values(last_seq=Job.last_seq + len(events)).returning(Job.last_seq)
    ).scalar_one()
    first = last - len(events) + 1
    now = utcnow()
    # One executemany of plain rows: the ORM's unit of work would cost ~10x more per event, and workers
    # write events from the training thread.
    rows = [{"job_id": job_id, "seq": first + i, "type": e.type, "kind": e.kind, "timestep": e.timestep,
             "episode": e.episode, "time": e.time or now, "data": to_jsonable_python(e.data)}
            for i, e in enumerate(events)]
    session.execute(insert(EVENTS), rows)
    # The charts' copy of the metrics, in the same transaction (jobs/metric_chunks.py).
    metric_chunks.append(session, job_id, metric_chunks.group_points(
        (row["seq"], row["kind"], row["timestep"], row["data"].get("values", {}))
        for row in rows if row["type"] == "metric"))
    session.info.setdefault(APPENDED_EVENTS, {})[job_id] = last  # for Database.on_commit
    return last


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
