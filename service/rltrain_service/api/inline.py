"""``read_in_loop``: a short read the event loop runs itself where that is cheap, instead of in a thread.

A plain ``def`` route runs in a worker thread, and on these small reads the hand-off (a queue, a
condition, two GIL switches) costs the API more CPU than the read: a third of a GET /jobs/{id}
(docs/benchmarks.md, fourteenth session). On SQLite a point read is a local file access of well under a
millisecond, so the loop runs it on a connection of its own (``Database.inline_reads``). A read that meets
a lock (rare under WAL: another connection's exclusive lock, a recovery) fails after a few milliseconds
and is run again in a thread, where it may wait as long as any read. On PostgreSQL every read is a round
trip that may hang on the network: there it always goes to a thread, which is also the plain version of
this function (tests/test_inline_reads.py holds the two equal).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ParamSpec, TypeVar

from fastapi.concurrency import run_in_threadpool
from sqlalchemy.exc import OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from rltrain_service.db.engine import Database

P = ParamSpec("P")
T = TypeVar("T")


async def read_in_loop(db: Database, read: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """``read(*args, **kwargs)``: in the event loop on SQLite, else (or when it met a lock) in a thread.
    ``read`` must only read, and only a few rows: while it runs nothing else in the API does."""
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
