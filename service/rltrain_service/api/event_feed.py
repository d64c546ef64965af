"""Wakes each WebSocket subscriber when its job has new events; sockets of one job at the same position
share one read of them.

Writers are other processes (other machines, with PostgreSQL), so the API learns of new events from the
backend's signal (``event_signal.py``: NOTIFY on PostgreSQL, a local socket on SQLite), which calls
``advance`` with the job's new last seq: that job's sockets wake with no read of their own. One poller
reads ``jobs.last_seq`` of the followed jobs every ``interval`` seconds, in one query, as the fallback
for a lost signal. A signalled seq is a hint: a socket that wakes and finds nothing new (a stale or
forged hint) says so with ``found_nothing_after``, and waits for the next real change.

A socket whose job moved past what it has sent asks ``page`` for its new events. Sockets that follow a
job live sit at the same ``seq``, so they get one shared read, each event already encoded as JSON text.
Events are append-only, so a page cached for ``after`` is always a correct prefix of what follows
``after``; a socket that needs more finds the job still ahead and asks again from its new position. An
empty page is the one answer that is not kept: it would be a prefix of everything, and lead nowhere.
"""

from __future__ import annotations

import asyncio
import logging
from collections import OrderedDict
from collections.abc import Awaitable, Callable
from typing import NamedTuple

from sqlalchemy import bindparam, select

from rltrain_service.api.inline import read_in_loop
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Job

log = logging.getLogger("rltrain.api")

PAGES_PER_JOB = 8  # cached reads per followed job (each up to one page of events)
_LAST_SEQS = select(Job.id, Job.last_seq).where(Job.id.in_(bindparam("ids", expanding=True)))


class EncodedEvent(NamedTuple):
    seq: int
    terminal: bool  # the job's terminal status event: the stream ends after it
    text: str  # the WebSocket message


class EventFeed:
    """Shared by every events socket of one API process; sockets ``join`` a job, read ``page``s and
    ``wait_past`` what they have sent, and ``leave``."""

    def __init__(self, db: Database, interval: float):
        self.db = db
        self.interval = interval
        # job id -> the last seq the poller or a worker's signal reported, kept while a socket follows
        # the job (not only while one waits): a signal that lands between a socket's read of its page
        # and its wait is not lost.
        self._latest: dict[str, int] = {}
        self._waiters: dict[str, set[asyncio.Event]] = {}
        self._poller: asyncio.Task[None] | None = None
        self._pages: dict[str, OrderedDict[int, asyncio.Future[list[EncodedEvent]]]] = {}
        self._followers: dict[str, int] = {}  # open sockets per job; its cached pages go with the last

    def join(self, job_id: str) -> None:
        self._followers[job_id] = self._followers.get(job_id, 0) + 1

    def leave(self, job_id: str) -> None:
        left = self._followers.get(job_id, 1) - 1
        if left > 0:
            self._followers[job_id] = left
        else:
            self._followers.pop(job_id, None)
            self._pages.pop(job_id, None)
            self._forget_if_unused(job_id)

    async def page(self, job_id: str, after: int,
                   fetch: Callable[[], Awaitable[list[EncodedEvent]]]) -> list[EncodedEvent]:
        """The job's events after ``after``: ``fetch()``'s result, shared with every socket that asks for
        the same position while it is cached."""
        pages = self._pages.setdefault(job_id, OrderedDict())
        shared = pages.get(after)
        if shared is None:
            shared = pages[after] = asyncio.ensure_future(fetch())
            while len(pages) > PAGES_PER_JOB:
                pages.popitem(last=False)
        try:
            events = await asyncio.shield(shared)
        except Exception:
            if pages.get(after) is shared:
                del pages[after]  # a failed read is not shared with later askers
            raise
        if not events and pages.get(after) is shared:
            # Nothing after ``after`` yet. Kept, this answer would be served again once the job moves on,
            # and the socket would spin between an empty page and a feed that says there is more.
            del pages[after]
        return events

    async def wait_past(self, job_id: str, seq: int, closed: asyncio.Event) -> None:
        """Return once the job has an event after ``seq``, or ``closed`` is set."""
        woken = asyncio.Event()
        waiters = self._waiters.setdefault(job_id, set())
        waiters.add(woken)
        self._ensure_poller()
        try:
            while self._latest.get(job_id, -1) <= seq and not closed.is_set():
                woken.clear()
                tasks = {asyncio.ensure_future(woken.wait()), asyncio.ensure_future(closed.wait())}
                try:
                    await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    for task in tasks:
                        task.cancel()
        finally:
            waiters.discard(woken)
            if not waiters:
                self._waiters.pop(job_id, None)
                self._forget_if_unused(job_id)

    def _forget_if_unused(self, job_id: str) -> None:
        if job_id not in self._followers and job_id not in self._waiters:
            self._latest.pop(job_id, None)

    def advance(self, job_id: str, last_seq: int) -> None:
        """A writer has committed the job's events up to ``last_seq``: wake its sockets now."""
        if job_id in self._followers or job_id in self._waiters:
            self._moved(job_id, last_seq)

    def hint(self, job_id: str) -> int | None:
        """The job's last seq as last signalled or polled (None: nothing known yet)."""
        return self._latest.get(job_id)

    def found_nothing_after(self, job_id: str, seq: int, hint_before_read: int | None) -> None:
        """A socket at ``seq`` read nothing newer although the hint it read under said there was: that
        hint was wrong (stale or forged); forget it, so the socket waits for the next signal or poll
        instead of waking again at once. A hint that changed during the read is kept: it is news."""
        latest = self._latest.get(job_id)
        if latest is not None and latest > seq and latest == hint_before_read:
            self._latest[job_id] = seq

    def _moved(self, job_id: str, seq: int) -> None:
        if seq > self._latest.get(job_id, -1):
            self._latest[job_id] = seq
            for woken in self._waiters.get(job_id, ()):
                woken.set()

    def _ensure_poller(self) -> None:
        if self._poller is None or self._poller.done():
            self._poller = asyncio.create_task(self._poll())

    def _read_last_seqs(self, job_ids: list[str]) -> dict[str, int]:
        # Core, not an ORM session: this runs every tick while anyone follows a job (~0.25 ms vs ~0.6 ms).
        with self.db.read_connection() as connection:
            return dict(connection.execute(_LAST_SEQS, {"ids": job_ids}).all())

    async def _poll(self) -> None:
        while self._waiters:
            try:
                latest = await read_in_loop(self.db, self._read_last_seqs, list(self._waiters))
            except Exception:  # a transient database error: the next tick tries again
                log.exception("event feed: reading jobs.last_seq failed")
                latest = {}
            for job_id, seq in latest.items():
                self._moved(job_id, seq)
            await asyncio.sleep(self.interval)

    async def close(self) -> None:
        if self._poller is not None:
            self._poller.cancel()
