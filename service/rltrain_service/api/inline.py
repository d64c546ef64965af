"""``read_in_loop`` and ``write_in_loop``: short reads and writes the event loop runs itself where that is
cheap, instead of in a thread.

A plain ``def`` route runs in a worker thread, and on these small reads the hand-off (a queue, a
condition, two GIL switches) costs the API more CPU than the read: a third of a GET /jobs/{id}
(docs/benchmarks.md, fourteenth session). On SQLite a point read is a local file access of well under a
millisecond, so the loop runs it on a connection of its own (``Database.inline_reads``). A read that meets
a lock (rare under WAL: another connection's exclusive lock, a recovery) fails after a few milliseconds
and is run again in a thread, where it may wait as long as any read. On PostgreSQL every read is a round
trip that may wait on the network, so the loop must not block on it: it runs on psycopg's asynchronous
connections (``Database.run_in_loop``), each statement awaited while the loop serves other requests. In a
thread instead, every round trip ended waiting to take the GIL back from the busy loop: a GET's own time
was p50 24-29 ms under load against SQLite's 2 (docs/benchmarks.md, seventeenth session). The thread is
the plain version of this function (tests/test_inline_reads.py holds them equal).

A submission's write is as short (a few rows), but it may wait for SQLite's write lock, which a worker
holds while it commits metrics, for as long as the lock timeout. In a thread that wait was cheap, but the
transaction was not: under load each of its SQLite calls gave up the GIL and waited up to a switch interval
to take it back from the busy loop: a POST's transaction took p50 23 / p90 115 ms (2 ms idle), and getting
to its thread and back p50 50 ms more (docs/benchmarks.md, sixteenth session). ``write_in_loop`` runs the
write in the loop on a connection of its own (``Database.transaction(wait=False)``) once the lock is free, and waits
for it asleep in the loop between tries, so other requests run meanwhile. On PostgreSQL the write runs on
the loop's asynchronous connections as the reads do, in one transaction; a thread running the same
transaction is the plain version (tests/test_inline_writes.py holds them equal).
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import Callable
from typing import ParamSpec, TypeVar

from fastapi.concurrency import run_in_threadpool
from sqlalchemy.exc import OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from rltrain_service.db.engine import Database, WriteWouldWait
from rltrain_service.db.faults import sqlite_lock_timeout

P = ParamSpec("P")
T = TypeVar("T")


async def read_in_loop(db: Database, read: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """``read(*args, **kwargs)``: in the event loop on SQLite, else (or when it met a lock) in a thread.
    ``read`` must only read, and only a few rows: while it runs nothing else in the API does."""
    if db.runs_in_loop:
        return await db.run_in_loop(read, *args, **kwargs)
    if db.reads_inline:
        try:
            with db.inline_reads():
                return read(*args, **kwargs)
        except PoolTimeout:
            pass  # the loop's connections are all in use (only with several event loops in one process)
        except OperationalError as exc:
            if "locked" not in str(exc.orig).lower():
                raise
    return await run_in_threadpool(read, *args, **kwargs)


#: Seconds between a waiting inline write's tries for the lock: from the first to the last, growing 1.5x.
#: Short, because the locks it waits for are held for milliseconds (a worker's commit).
WRITE_RETRY_DELAYS = (0.0005, 0.002)


async def write_in_loop(db: Database, write: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """``write(*args, **kwargs)`` in one write transaction (``write``'s own ``db.write()`` blocks are
    savepoints of it), committed when this returns: in the event loop on SQLite, waiting asleep for the
    writer turn and SQLite's lock, and failing as a plain write does ("database is locked", a transient
    fault) when they stay taken for the database's lock timeout; on PostgreSQL on the loop's asynchronous
    connections (``Database.run_in_loop``). ``write`` must be short (a few rows): on SQLite nothing else in
    the API runs meanwhile."""
    if db.runs_in_loop:
        return await db.run_in_loop(functools.partial(_in_one_transaction, db, write, *args, **kwargs))
    if not db.reads_inline:
        return await run_in_threadpool(functools.partial(_in_one_transaction, db, write, *args, **kwargs))
    deadline = time.monotonic() + db.lock_timeout
    delay, longest = WRITE_RETRY_DELAYS
    while True:
        try:
            with db.transaction(wait=False):
                return write(*args, **kwargs)
        except WriteWouldWait:
            if time.monotonic() + delay > deadline:
                raise sqlite_lock_timeout() from None
        await asyncio.sleep(delay)
        delay = min(delay * 1.5, longest)


def _in_one_transaction(db: Database, write: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    with db.transaction():
        return write(*args, **kwargs)
