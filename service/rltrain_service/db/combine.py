"""Group commit on SQLite: the short writes that wait for the writer at one moment share one transaction.

SQLite has one writer, so under a burst of submissions each one waits for every submission before it
to take the write lock, write and commit in turn (docs/benchmarks.md: 15-19 submissions queued at about
30 ms each). ``WriteCombiner.run(work)`` queues ``work`` instead; the first caller that finds no batch
in progress becomes its leader, takes every queued work (its own included) and runs them in one
``Database.write`` transaction, each in a savepoint of its own, and commits once. The others sleep until
their work is done. A work that raises rolls back its own statements only, and its caller gets the
exception; when the transaction itself fails (the lock not taken in time, the commit refused), every
caller in the batch gets that error, and none of their statements is committed.

A work must be what one caller would run in ``Database.write``: statements on the session it is given,
no waiting on another thread. It may read what earlier works of its batch wrote (one transaction, as
if they had committed just before it).

A caller whose work is not yet taken into a batch gives up after the database's lock timeout, as a
plain write would ("database is locked", a transient fault); once taken, it waits for the batch's end
(bounded by the leader's own lock timeout and the batch's statements), so no caller is told "failed"
about work that then commits. A caller may so wait up to about twice the lock timeout in all: once for a
batch to take it, once for that batch's leader to take SQLite's lock.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from sqlalchemy.orm import Session

from rltrain_service.db.faults import sqlite_lock_timeout

if TYPE_CHECKING:
    from rltrain_service.db.engine import Database

T = TypeVar("T")

#: The most works one transaction takes (the others wait for the next): bounds how long one batch holds
#: SQLite's lock against the workers' heartbeats.
MAX_BATCH = 64


@dataclass(eq=False)
class _Work(Generic[T]):
    work: Callable[[Session], T]
    result: Any = None
    error: BaseException | None = None
    taken: bool = False
    done: bool = False


class WriteCombiner:
    """One per ``Database`` (SQLite): see the module's docstring."""

    def __init__(self, db: Database):
        self.db = db
        self._changed = threading.Condition()
        self._queued: list[_Work[Any]] = []
        self._leading = False
        self.batches = 0  # how many transactions ran (tests and benchmarks read it)

    def run(self, work: Callable[[Session], T]) -> T:
        item: _Work[T] = _Work(work)
        deadline = time.monotonic() + self.db.lock_timeout
        with self._changed:
            self._queued.append(item)
            while self._leading and not item.done:
                if item.taken:
                    self._changed.wait()
                    continue
                left = deadline - time.monotonic()
                if left <= 0:
                    self._queued.remove(item)
                    raise sqlite_lock_timeout()
                self._changed.wait(left)
            if not item.done:
                self._leading = True
                # Its own work first: with more than MAX_BATCH queued, a leader must not run only others'.
                others = [queued for queued in self._queued if queued is not item]
                batch, self._queued = [item, *others[:MAX_BATCH - 1]], others[MAX_BATCH - 1:]
                for queued in batch:
                    queued.taken = True
        if not item.done:
            try:
                self._run_batch(batch)
            finally:
                with self._changed:
                    self._leading = False
                    self._changed.notify_all()
        if item.error is not None:
            raise item.error
        return item.result

    def _run_batch(self, batch: list[_Work[Any]]) -> None:
        from rltrain_service.db.engine import APPENDED_EVENTS

        self.batches += 1
        try:
            with self.db.write() as session:
                for item in batch:
                    appended = dict(session.info.get(APPENDED_EVENTS, {}))
                    try:
                        with session.begin_nested():
                            item.result = item.work(session)
                    except Exception as exc:  # its statements are rolled back; the others' stay
                        item.error, item.result = exc, None
                        session.info[APPENDED_EVENTS] = appended  # nor is it announced
        except BaseException as exc:  # nothing of the batch is committed
            for item in batch:
                item.error, item.result = exc, None
            if not isinstance(exc, Exception):
                raise
        finally:
            for item in batch:
                item.done = True
