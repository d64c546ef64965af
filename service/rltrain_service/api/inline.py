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
write in the loop on a connection of its own (``Database.transaction(wait=False)``) once the lock is free,
and waits for it asleep in the loop between tries, so other requests run meanwhile; the writes that find
the lock taken queue in the order they came and share the transaction that gets it (``_LoopWrites``). On
PostgreSQL the write runs on the loop's asynchronous connections as the reads do, in one transaction; a
thread running the same transaction is the plain version (tests/test_inline_writes.py holds them equal).
"""

from __future__ import annotations

import asyncio
import collections
import functools
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ParamSpec, TypeVar

from fastapi.concurrency import run_in_threadpool
from sqlalchemy.exc import OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from rltrain_service.db.engine import APPENDED_EVENTS, Database, WriteWouldWait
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


#: Seconds between the waiting writes' tries for the lock: from the first to the last, growing 1.5x.
#: Short, because the locks they wait for are held for milliseconds (a commit).
WRITE_RETRY_DELAYS = (0.0005, 0.002)
#: The most waiting writes one shared transaction takes (the rest go in the next, after other requests
#: have had the loop): it runs them all without giving the loop back, so this bounds that stall (about
#: 1-4 ms a write under load) and how long it holds SQLite's lock against the workers' commits.
MAX_SHARED = 16


async def write_in_loop(db: Database, write: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """``write(*args, **kwargs)`` in a write transaction (``write``'s own ``db.write()`` blocks are
    savepoints of it), committed when this returns: on SQLite in the event loop, at once when SQLite's lock
    is free and no other write of this loop waits, else queued behind those that wait (``_LoopWrites``),
    and failing as a plain write does ("database is locked", a transient fault) when the lock stays taken
    for the database's lock timeout; on PostgreSQL on the loop's asynchronous connections
    (``Database.run_in_loop``). ``write`` must be short (a few rows): on SQLite nothing else in the API
    runs meanwhile, and it may share its transaction with the other writes that waited with it: what it
    reads must go through its ``db.write()`` session (which sees what those wrote before it), not
    ``db.read()`` (another connection, which sees only what is committed)."""
    if db.runs_in_loop:
        return await db.run_in_loop(functools.partial(_in_one_transaction, db, write, *args, **kwargs))
    if not db.reads_inline:
        return await run_in_threadpool(functools.partial(_in_one_transaction, db, write, *args, **kwargs))
    return await _LoopWrites.of(db).run(functools.partial(write, *args, **kwargs))


@dataclass(eq=False)
class _Waiting:
    run: Callable[[], Any]
    done: asyncio.Future[Any]
    deadline: float
    alone: bool = False  # it failed in a shared transaction: it runs again in one of its own


class _LoopWrites:
    """One event loop's SQLite writes that found the lock taken, in the order they came (group commit).

    Under load SQLite's lock was free about half the time, yet a waiting write could wait 180 ms: each
    waiter tried again only when the busy loop got back to it, and a write that had just arrived took the
    lock first (docs/benchmarks.md, twenty-seventh session). Here a write that finds others waiting queues
    behind them; one task tries for the lock, and when it gets it, every queued write runs in that one
    transaction, each in a savepoint of its own, committed once. A write that raises rolls back its own
    statements only; when others shared its transaction it runs again alone after their commit (its reads,
    on other connections, could not see what they had written: an Idempotency-Key's winner, say), so each
    write's result is what it would be run alone after those before it. When the transaction itself fails
    (its commit refused) every write in it gets that error, and none of it is committed.
    """

    _by_loop: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, dict[Database, _LoopWrites]] = \
        weakref.WeakKeyDictionary()

    def __init__(self, db: Database) -> None:
        self.db = db
        self.queue: collections.deque[_Waiting] = collections.deque()
        self.trier: asyncio.Task[None] | None = None

    @classmethod
    def of(cls, db: Database) -> _LoopWrites:
        per_db = cls._by_loop.setdefault(asyncio.get_running_loop(), {})
        if db not in per_db:
            per_db[db] = cls(db)
        return per_db[db]

    async def run(self, write: Callable[[], T]) -> T:
        if not self.queue:
            try:
                with self.db.transaction(wait=False):
                    return write()
            except WriteWouldWait:
                pass
        waiting = _Waiting(write, asyncio.get_running_loop().create_future(),
                           time.monotonic() + self.db.lock_timeout)
        self.queue.append(waiting)
        if self.trier is None:
            self.trier = asyncio.get_running_loop().create_task(self._try_until_done())
        return await waiting.done

    async def _try_until_done(self) -> None:
        delay, longest = WRITE_RETRY_DELAYS
        batch: list[_Waiting] = []
        try:
            while self.queue:
                await asyncio.sleep(delay)
                self._give_up_expired()
                batch = self._next_batch()
                if not batch:
                    continue
                try:
                    self._run_shared(batch)
                except WriteWouldWait:
                    self.queue.extendleft(reversed(batch))
                    delay = min(delay * 1.5, longest)
                    continue
                batch = []
                delay = WRITE_RETRY_DELAYS[0]
        finally:
            # Only when this task is cancelled (its loop closing) or a write raised what is not an
            # Exception: no caller is left waiting for an answer that will not come.
            self.trier = None
            for waiting in (*batch, *self.queue):
                if not waiting.done.done():
                    waiting.done.cancel()
            self.queue.clear()

    def _give_up_expired(self) -> None:
        now = time.monotonic()
        kept: collections.deque[_Waiting] = collections.deque()
        for waiting in self.queue:
            if waiting.done.done():
                continue  # its caller is gone
            if now > waiting.deadline:
                waiting.done.set_exception(sqlite_lock_timeout())
            else:
                kept.append(waiting)
        self.queue = kept

    def _next_batch(self) -> list[_Waiting]:
        if self.queue and self.queue[0].alone:
            return [self.queue.popleft()]
        batch: list[_Waiting] = []
        while self.queue and not self.queue[0].alone and len(batch) < MAX_SHARED:
            batch.append(self.queue.popleft())
        return batch

    def _run_shared(self, batch: list[_Waiting]) -> None:
        outcomes: list[tuple[_Waiting, bool, Any]] = []
        try:
            with self.db.transaction(wait=False):
                for waiting in batch:
                    outcomes.append((waiting, *_in_savepoint(self.db, waiting.run)))
        except WriteWouldWait:
            raise
        except Exception as exc:  # the shared transaction failed: nothing of it is committed
            for waiting in batch:
                if not waiting.done.done():
                    waiting.done.set_exception(exc)
            return
        retry: list[_Waiting] = []
        for waiting, ok, value in outcomes:
            if waiting.done.done():
                continue
            if ok:
                waiting.done.set_result(value)
            elif len(batch) > 1 and not waiting.alone:
                waiting.alone = True
                retry.append(waiting)
            else:
                waiting.done.set_exception(value)
        self.queue.extendleft(reversed(retry))


def _in_savepoint(db: Database, write: Callable[[], T]) -> tuple[bool, Any]:
    """(True, ``write()``) or (False, its exception), its statements and announced events rolled back."""
    try:
        with db.write() as session:
            announced = dict(session.info.get(APPENDED_EVENTS, {}))
            try:
                return True, write()
            except BaseException:
                session.info[APPENDED_EVENTS] = announced
                raise
    except Exception as exc:
        return False, exc


def _in_one_transaction(db: Database, write: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    with db.transaction():
        return write(*args, **kwargs)
