"""The per-minute submission budget of each user, kept in the database (``submissions``): every API
process (``RLTRAIN_API_PROCESSES``, replicas on other machines sharing one PostgreSQL) counts against the
same window.

A submission (a job, a group of seeds, a sweep) takes its place in the write transaction that stores it,
so it counts only once it is accepted: a refused or invalid request, or a retry that replays an earlier
job, leaves nothing behind, and a submission that fails after taking its place gives it back with its
rollback. Concurrent submissions cannot pass the same count: SQLite has one writer, and on PostgreSQL
they take turns per owner (``owner_turn``). The rows of a user's window are deleted as its next
submissions arrive, so the table holds at most about a minute of submissions.
"""

from __future__ import annotations

import math
from datetime import timedelta

from sqlalchemy import delete, func, insert, select, text
from sqlalchemy.orm import Session

from rltrain_service.db.models import SUBMISSIONS, utcnow
from rltrain_service.errors import RateLimited

WINDOW_SECONDS = 60.0

def owner_turn(session: Session, owner: str) -> None:
    """On PostgreSQL, wait for ``owner``'s other submissions to commit: under read committed two
    transactions would each count (this budget, the active-job limit) before either inserts. SQLite's one
    writer already serializes them. Held to the end of the transaction; taking it again is free."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(hashtext(:key))"), {"key": f"rltrain.owner:{owner}"})


def take_submission(session: Session, owner: str, per_minute: int | None) -> None:
    """Count one submission by ``owner`` in this write transaction, or raise RateLimited (with how many
    seconds until a place frees) when the last minute already holds ``per_minute`` of theirs."""
    if per_minute is None:
        return
    owner_turn(session, owner)
    now = utcnow()
    window = SUBMISSIONS.c.owner == owner
    session.execute(delete(SUBMISSIONS).where(window, SUBMISSIONS.c.at <= now - timedelta(seconds=WINDOW_SECONDS)))
    count, oldest = session.execute(select(func.count(), func.min(SUBMISSIONS.c.at)).where(window)).one()
    if count >= per_minute:
        retry = max(1, math.ceil(WINDOW_SECONDS - (now - oldest).total_seconds()))
        raise RateLimited(f"more than {per_minute} submissions in a minute; retry in {retry} s", retry)
    session.execute(insert(SUBMISSIONS), {"owner": owner, "at": now})
