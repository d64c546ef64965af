"""The per-minute submission budget of each user, kept in the database (``submissions``): every API
process (``RLTRAIN_API_PROCESSES``, replicas on other machines sharing one PostgreSQL) counts against the
same window.

A submission (a job, a group of seeds, a sweep) takes its place in the write transaction that stores it,
as that transaction's last step (``jobs/store.admit``), so it counts only once it is accepted: a refused
or invalid request, or a retry that replays an earlier job, leaves nothing behind, and a submission that
fails after taking its place gives it back with its rollback. Concurrent submissions cannot pass the
same count: SQLite has one writer, and on PostgreSQL they take turns per owner (``owner_turn``). Rows
that have left the window are deleted now and then (``PRUNE_EVERY``), so the table holds about a minute
of submissions.
"""

from __future__ import annotations

import itertools
import math
from datetime import timedelta

from sqlalchemy import String, bindparam, delete, func, insert, select, text
from sqlalchemy.orm import Session

from rltrain_service.db import raw_sqlite
from rltrain_service.db.models import SUBMISSIONS, UTCDateTime, utcnow
from rltrain_service.errors import RateLimited

WINDOW_SECONDS = 60.0
#: Every this many submissions an API process accepts, the one that lands deletes every user's rows that
#: have left the window: the table holds about a minute of submissions, and the others pay nothing for it.
PRUNE_EVERY = 64
_accepted = itertools.count(1)

# Built once: a submission's transaction holds SQLite's one write lock, and building these per call cost
# more than running them. The insert is conditional, one statement on the path of every accepted
# submission; the window is read again only to say how long a refused one should wait.
_WINDOW = (SUBMISSIONS.c.owner == bindparam("owner")) & (SUBMISSIONS.c.at > bindparam("cutoff"))
_ADD_IF_ROOM = insert(SUBMISSIONS).from_select(
    ["owner", "at"],
    select(bindparam("owner", type_=String), bindparam("now", type_=UTCDateTime))
    .where(select(func.count()).select_from(SUBMISSIONS).where(_WINDOW).scalar_subquery() < bindparam("limit"))
).returning(SUBMISSIONS.c.pk)  # (rowcount of an INSERT ... SELECT is -1 on psycopg)
_OLDEST = select(func.min(SUBMISSIONS.c.at)).where(_WINDOW)
_PRUNE = delete(SUBMISSIONS).where(SUBMISSIONS.c.at <= bindparam("cutoff"))
_OWNER_LOCK = text("SELECT pg_advisory_xact_lock(hashtext(:key))")


def owner_turn(session: Session, owner: str) -> None:
    """On PostgreSQL, wait for ``owner``'s other submissions to commit: under read committed two
    transactions would each count (this budget, the active-job limit) before either inserts. SQLite's one
    writer already serializes them. Held to the end of the transaction; taking it again is free."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(_OWNER_LOCK, {"key": f"rltrain.owner:{owner}"})


def take_submission(session: Session, owner: str, per_minute: int | None) -> None:
    """Count one submission by ``owner`` in this write transaction, or raise RateLimited (with how many
    seconds until a place frees) when the last minute already holds ``per_minute`` of theirs."""
    if per_minute is None:
        return
    owner_turn(session, owner)
    connection = session.connection()  # Core statements: the ORM's execute path costs more than they do
    now = utcnow()
    cutoff = now - timedelta(seconds=WINDOW_SECONDS)
    window = {"owner": owner, "cutoff": cutoff}
    added = raw_sqlite.scalar(session, _ADD_IF_ROOM, {**window, "now": now, "limit": per_minute})
    if added is None:
        oldest = connection.execute(_OLDEST, window).scalar_one()
        retry = max(1, math.ceil(WINDOW_SECONDS - (now - oldest).total_seconds()))
        raise RateLimited(f"more than {per_minute} submissions in a minute; retry in {retry} s", retry)
    if next(_accepted) % PRUNE_EVERY == 0:
        connection.execute(_PRUNE, {"cutoff": cutoff})
