"""The database handle: one engine, write transactions and read transactions.

On SQLite every connection runs with WAL, a busy timeout and foreign keys on, and every write
transaction starts with ``BEGIN IMMEDIATE``: it takes the write lock up front, so two processes never
deadlock upgrading a read lock and fail with "database is locked". Reads use a plain deferred BEGIN,
which under WAL never blocks a writer.

SQLite has one writer at a time, so within one process the write transactions queue on a lock of their
own (``Database.write``) before they ask for SQLite's: a request waits its turn asleep instead of every
waiting thread polling ``BEGIN IMMEDIATE`` and taking the GIL from the one that holds the lock.

On SQLite a thread may also read on a connection of its own with a short busy timeout
(``Database.inline_reads``): the API's event loop runs its short reads that way rather than handing each
to a worker thread (api/inline.py). It may also write on one without ever waiting
(``Database.transaction(wait=False)``): the write lock is taken at once or not at all, and the loop, not
SQLite's busy handler, does the waiting, asleep between tries.
"""

from __future__ import annotations

import asyncio
import functools
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import TYPE_CHECKING, Any, ParamSpec, TypeVar

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.ext.asyncio import AsyncEngine, create_async_engine
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.util.concurrency import greenlet_spawn

from rltrain_service.db import defaults
from rltrain_service.db.faults import sqlite_lock_timeout
from rltrain_service.event_signal import NOTIFY, commit_signal_for, encode_line

if TYPE_CHECKING:
    from rltrain_service.settings import Settings

_READ_OPTION = "rltrain_read_only"
#: SQLite: when this thread's write must give up (its turn and SQLite's lock share one lock timeout).
_WRITE_DEADLINE = threading.local()
#: Connections kept open per process on SQLite: one per thread that may run a request or a write at once
#: (the API's thread pool has 40), so a busy API does not open and configure a new one per request.
SQLITE_POOL_SIZE = 40
#: SQLite: how long a read on a thread's own connection (``Database.inline_reads``) waits for a lock before
#: it fails, so that whoever runs it (the API's event loop) can hand the read to a thread instead.
INLINE_READ_BUSY_MS = 20
# session.info key: {job id: last seq} of the events a write transaction appended (jobs/events.py)
APPENDED_EVENTS = "rltrain.appended_events"

P = ParamSpec("P")
T = TypeVar("T")


class WriteWouldWait(Exception):
    """``Database.transaction(wait=False)`` could not start at once: this process's writer turn or SQLite's
    write lock is taken. Nothing was written; try again later."""


class _Sessions:
    """One engine's sessions: write transactions, and reads on the same engine marked read-only."""

    def __init__(self, engine: Engine):
        self.engine = engine
        self.write = sessionmaker(engine, expire_on_commit=False)
        self.read_engine = engine.execution_options(**{_READ_OPTION: True})
        self.read = sessionmaker(self.read_engine, expire_on_commit=False)


class Database:
    """Holds the engine; ``write()`` and ``read()`` give sessions inside one transaction.

    Every write transaction that appended events tells the API (``event_signal.py``): on PostgreSQL it
    NOTIFYs before it commits; on SQLite ``on_commit`` (by default the local socket's sender) is called
    after the commit with ``{job id: last seq}``.
    """

    def __init__(self, url: str, on_commit: Callable[[Mapping[str, int]], None] | None = None,
                 lock_timeout: float = defaults.LOCK_TIMEOUT, pool_size: int = defaults.POOL_SIZE,
                 max_overflow: int = defaults.MAX_OVERFLOW):
        self.url = url
        parsed = make_url(url)
        self.is_sqlite = parsed.get_backend_name() == "sqlite"
        self.notifies = parsed.get_backend_name() == "postgresql"
        self.on_commit = on_commit if on_commit is not None else commit_signal_for(url)
        self.lock_timeout = lock_timeout
        # SQLite only: this process's writers take turns here (see the module's docstring).
        self._writer_turn = threading.RLock() if self.is_sqlite else None
        if self.is_sqlite:
            prepare_sqlite_file(url)
            self.engine: Engine = create_engine(url, connect_args={"timeout": lock_timeout},
                                                pool_size=SQLITE_POOL_SIZE, max_overflow=SQLITE_POOL_SIZE)
            _configure_sqlite(self.engine, int(lock_timeout * 1000))
        else:
            self.engine = create_engine(url, pool_pre_ping=True, pool_size=pool_size, max_overflow=max_overflow)
        self._main = _Sessions(self.engine)
        # Per context, not per thread: on PostgreSQL the event loop's requests share its thread and
        # interleave (``run_in_loop``); elsewhere each thread has its own context, as it had its own
        # thread-local before. Whether this context reads inline, the one transaction's session of
        # ``transaction()``, and whether it runs on the loop's asynchronous engine:
        self._reads_inline_on: ContextVar[bool] = ContextVar(f"rltrain.db.{id(self)}.inline", default=False)
        self._shared_session: ContextVar[Session | None] = ContextVar(f"rltrain.db.{id(self)}.session",
                                                                       default=None)
        self._on_loop_engine: ContextVar[bool] = ContextVar(f"rltrain.db.{id(self)}.loop", default=False)
        self._loop_engine: AsyncEngine | None = None
        self._loop_engine_loop: asyncio.AbstractEventLoop | None = None
        self._loop: _Sessions | None = None
        if not self.is_sqlite:
            # The event loop's PostgreSQL connections: psycopg's asynchronous ones, driven through
            # SQLAlchemy's asyncio extension, so that the loop's short reads and writes never need a
            # thread (``run_in_loop``). Its sync_engine is a plain Engine for the same sessions.
            self._loop_engine = create_async_engine(url, pool_pre_ping=True, pool_size=2 * pool_size,
                                                    max_overflow=max_overflow)
            self._loop = _Sessions(self._loop_engine.sync_engine)
        self._inline: _Sessions | None = None
        if self.is_sqlite:
            # A pool of its own: an inline read is synchronous, so one event loop uses one connection at a
            # time, and a read that finds none free (several loops at once) fails at once like a locked one.
            inline_engine = create_engine(url, connect_args={"timeout": INLINE_READ_BUSY_MS / 1000},
                                          pool_size=2, max_overflow=6, pool_timeout=0)
            _configure_sqlite(inline_engine, INLINE_READ_BUSY_MS)
            self._inline = _Sessions(inline_engine)

    @classmethod
    def for_settings(cls, settings: Settings) -> Database:
        """The database the settings name, with their lock timeout and pool sizes: how every process of
        the service opens it."""
        return cls(settings.resolved_database_url(), lock_timeout=settings.database_lock_timeout,
                   pool_size=settings.db_pool_size, max_overflow=settings.db_max_overflow)

    @property
    def engines(self) -> tuple[Engine, ...]:
        """Every engine this handle opens connections with: the main one, and the inline one on SQLite or
        the event loop's (its sync_engine) on PostgreSQL."""
        return tuple(sessions.engine for sessions in (self._main, self._inline, self._loop) if sessions is not None)

    @property
    def runs_in_loop(self) -> bool:
        """Whether ``run_in_loop`` is available (PostgreSQL, through its asynchronous driver)."""
        return self._loop_engine is not None

    async def run_in_loop(self, fn: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
        """``fn(*args, **kwargs)`` in the running event loop, its ``read()``, ``write()`` and
        ``transaction()`` on the loop's asynchronous PostgreSQL connections: each statement is awaited (the
        loop serves other requests meanwhile) instead of run in a thread that must take the GIL back from
        the loop after every round trip. PostgreSQL only (``runs_in_loop``).

        ``fn`` is plain synchronous code: SQLAlchemy runs it in a greenlet that switches back to the loop
        whenever a statement waits for the server (``AsyncConnection.run_sync`` does the same)."""
        if self._loop_engine is None:
            raise RuntimeError("run_in_loop is for PostgreSQL only")
        loop = asyncio.get_running_loop()
        if loop is not self._loop_engine_loop:
            # Asynchronous connections belong to the loop that opened them: a new loop (a test's second
            # asyncio.run) starts a fresh pool; the old loop's connections are dropped, not closed.
            self._loop_engine.sync_engine.dispose(close=False)
            self._loop_engine_loop = loop

        def run() -> T:
            # This greenlet shares the calling task's context, and no other task's.
            token = self._on_loop_engine.set(True)
            try:
                return fn(*args, **kwargs)
            finally:
                self._on_loop_engine.reset(token)

        return await greenlet_spawn(run)

    async def close_loop_engine(self) -> None:
        """Close the event loop's PostgreSQL connections (from that loop, before it ends)."""
        if self._loop_engine is not None and self._loop_engine_loop is asyncio.get_running_loop():
            await self._loop_engine.dispose()
            self._loop_engine_loop = None

    @property
    def reads_inline(self) -> bool:
        """Whether ``inline_reads`` is available (SQLite: a read is a local file access, not a round trip)."""
        return self._inline is not None

    @contextmanager
    def inline_reads(self) -> Iterator[None]:
        """Within it, this thread's ``read()`` and ``read_connection()`` use connections of their own whose
        busy timeout is INLINE_READ_BUSY_MS: a read meeting a lock fails fast (OperationalError, "database
        is locked") instead of waiting, and so does one finding no such connection free (TimeoutError).
        ``write()`` is refused meanwhile: a write may wait for SQLite's lock for ``lock_timeout``. SQLite
        only (``reads_inline``)."""
        if not self.reads_inline:
            raise RuntimeError("inline reads are for SQLite only")
        if self._reading_inline():
            yield
            return
        token = self._reads_inline_on.set(True)
        try:
            yield
        finally:
            self._reads_inline_on.reset(token)

    def _reading_inline(self) -> bool:
        return self._reads_inline_on.get()

    @contextmanager
    def transaction(self, *, wait: bool = True) -> Iterator[None]:
        """One write transaction for everything this thread writes within it: its ``write()`` blocks are
        savepoints of it (an error rolls back that block's statements and
        propagates), and it commits when the block ends, or rolls back when it raises.

        ``wait=False`` (SQLite only, for the API's event loop, which must never block on a lock:
        api/inline.py) never waits: it takes this process's writer turn and SQLite's write lock at once, on
        a connection of its own, or raises ``WriteWouldWait`` having written nothing; within it reads are
        inline reads (``inline_reads``)."""
        if self._shared_session.get() is not None:
            raise RuntimeError("a transaction() inside another")
        with self.write(wait=wait) as session:
            shared = self._shared_session.set(session)
            inline = self._reads_inline_on.set(True) if not wait else None
            try:
                yield
            finally:
                if inline is not None:
                    self._reads_inline_on.reset(inline)
                self._shared_session.reset(shared)

    @contextmanager
    def write(self, *, wait: bool = True) -> Iterator[Session]:
        """A session in a write transaction, committed on success and rolled back on error (within
        ``transaction()``: a savepoint of its transaction). ``wait=False``: see ``transaction()``."""
        shared = self._shared_session.get()
        if shared is not None:
            with shared.begin_nested():
                yield shared
            return
        if self._reading_inline():
            raise RuntimeError("a write inside inline_reads(): a write may wait seconds for SQLite's lock")
        maker = self._loop.write if self._loop is not None and self._on_loop_engine.get() else self._main.write
        if not wait:
            if self._inline is None:
                raise RuntimeError("a write that never waits is for SQLite only")
            maker = self._inline.write
        with self._writers_take_turns(wait), maker.begin() as session:
            if not wait:
                _begin_at_once(session)
            yield session
            appended = session.info.get(APPENDED_EVENTS)
            if appended and self.notifies:  # delivered by PostgreSQL when (and only if) this commits
                session.execute(NOTIFY, {"lines": [encode_line(job_id, seq) for job_id, seq in appended.items()]})
        if appended and self.on_commit is not None:
            self.on_commit(appended)

    @contextmanager
    def _writers_take_turns(self, wait: bool = True) -> Iterator[None]:
        turn = self._writer_turn
        if turn is None:
            yield
            return
        if not wait:
            if not turn.acquire(blocking=False):
                raise WriteWouldWait("this process's writer turn is taken")
            try:
                yield
            finally:
                turn.release()
            return
        outermost = getattr(_WRITE_DEADLINE, "at", None) is None
        if outermost:  # the wait for the turn and then for SQLite's lock together take at most lock_timeout
            _WRITE_DEADLINE.at = time.monotonic() + self.lock_timeout
        try:
            if not turn.acquire(timeout=self.lock_timeout):
                # what BEGIN IMMEDIATE raises when another process holds the lock as long: a transient fault
                raise sqlite_lock_timeout()
            try:
                yield
            finally:
                turn.release()
        finally:
            if outermost:
                _WRITE_DEADLINE.at = None

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A session in a read-only transaction."""
        with self._for_reads().read() as session, session.begin():
            yield session

    @contextmanager
    def read_connection(self) -> Iterator[Connection]:
        """A Core connection in a read-only transaction: for hot reads that need no ORM session."""
        with self._for_reads().read_engine.connect() as connection, connection.begin():
            yield connection

    def _for_reads(self) -> _Sessions:
        """Where this context reads: the inline connections (SQLite, ``inline_reads``), the event loop's
        asynchronous ones (PostgreSQL, ``run_in_loop``), or the main pool."""
        if self._inline is not None and self._reading_inline():
            return self._inline
        if self._loop is not None and self._on_loop_engine.get():
            return self._loop
        return self._main

    def dispose(self) -> None:
        """Close the connections (the event loop's PostgreSQL ones are closed by ``close_loop_engine``
        from their loop; any left are dropped here)."""
        self.engine.dispose()
        if self._inline is not None:
            self._inline.engine.dispose()
        if self._loop_engine is not None:
            self._loop_engine.sync_engine.dispose(close=False)
        close = getattr(self.on_commit, "close", None)
        if close is not None:
            close()


#: PostgreSQL's largest bytea value.
POSTGRES_MAX_BLOB_BYTES = 2**30 - 1


@functools.lru_cache(maxsize=8)
def max_blob_bytes(url: str) -> int:
    """The largest checkpoint the database can store in one value: SQLite's length limit as built
    (1,000,000,000 bytes by default), or PostgreSQL's 1 GiB."""
    if make_url(url).get_backend_name() != "sqlite":
        return POSTGRES_MAX_BLOB_BYTES
    connection = sqlite3.connect(":memory:")
    try:
        return int(connection.getlimit(sqlite3.SQLITE_LIMIT_LENGTH))
    finally:
        connection.close()


def prepare_sqlite_file(url: str) -> None:
    """Create a SQLite database's folder (0700) and empty file (0600) before SQLite would, with the default
    umask, make them readable by every local user; SQLite gives the -wal and -shm files the database
    file's mode. Existing files and folders keep theirs."""
    database = make_url(url).database
    if make_url(url).get_backend_name() != "sqlite" or not database or database == ":memory:":
        return
    path = Path(database)
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        pass


def _configure_sqlite(engine: Engine, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:
        # Let SQLAlchemy, not the sqlite3 module, decide where transactions begin.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={busy_timeout_ms}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection) -> None:
        if connection.get_execution_options().get(_READ_OPTION):
            connection.exec_driver_sql("BEGIN")
        else:
            deadline = getattr(_WRITE_DEADLINE, "at", None)  # set by Database.write: what its turn left
            timeout = busy_timeout_ms / 1000 if deadline is None else max(deadline - time.monotonic(), 0.0)
            take_write_lock(connection.connection.driver_connection, timeout, restore_ms=busy_timeout_ms)


def _begin_at_once(session: Session) -> None:
    """Start ``session``'s write transaction with one try of ``BEGIN IMMEDIATE``: WriteWouldWait if another
    connection holds SQLite's write lock."""
    _WRITE_DEADLINE.at = time.monotonic()  # what _on_begin reads: no time left, so one try
    try:
        session.connection()
    except OperationalError as exc:
        if "locked" in str(exc.orig).lower():
            raise WriteWouldWait("SQLite's write lock is taken") from None
        raise
    finally:
        _WRITE_DEADLINE.at = None


def take_write_lock(raw: Any, timeout: float, restore_ms: int | None = None) -> None:
    """``BEGIN IMMEDIATE`` on a sqlite3 connection, waiting up to ``timeout`` seconds for another writer;
    the connection's busy timeout is ``restore_ms`` afterwards (default: ``timeout``).

    SQLite's own busy handler (what ``busy_timeout`` installs) sleeps 1, 2, 5, 10, ... then 100 ms between
    tries, so a lock held a few milliseconds could cost a waiting request 100 ms or more, and under load
    that was the tail of POST /jobs (docs/benchmarks.md). Here the wait polls every 0.5 to 2 ms, with the
    busy handler off meanwhile. ``raw.execute("BEGIN IMMEDIATE")`` under the busy timeout is the plain
    version: the same lock and the same error when it times out (tests/test_storage.py holds them equal).
    """
    deadline = time.monotonic() + timeout
    delay = 0.0005
    raw.execute("PRAGMA busy_timeout=0")
    try:
        while True:
            try:
                raw.execute("BEGIN IMMEDIATE")
                return
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc).lower() or time.monotonic() + delay > deadline:
                    raise OperationalError("BEGIN IMMEDIATE", None, exc) from exc
            time.sleep(delay)
            delay = min(delay * 1.5, 0.002)
    finally:
        raw.execute(f"PRAGMA busy_timeout={int(timeout * 1000) if restore_ms is None else restore_ms}")

