"""Which database errors pass, and how to ride them out: the one place that tells a transient fault
(retry it; answer 503) from an error that will not go away by itself.

Transient: a SQLite lock held past the lock timeout, a full disk, a read-only or failing file system;
a PostgreSQL connection refused, dropped or terminated (a restart, a failover, ``pg_terminate_backend``),
a server shutting down or out of disk, a pool with no free connection. Their descriptions name the
fault, never the SQL, its parameters or a path: they go into public error messages.
"""

from __future__ import annotations

import errno
import logging
import sqlite3
import threading
import time
from collections.abc import Callable
from typing import TypeVar

from sqlalchemy import exc as sa_exc

log = logging.getLogger("rltrain.db")

T = TypeVar("T")

def sqlite_lock_timeout() -> sa_exc.OperationalError:
    """What ``BEGIN IMMEDIATE`` raises when another writer holds SQLite's lock past the timeout: raised as
    well by the waits in front of it (this process's writer turn, the event loop's inline write), so every
    caller meets one transient fault however its wait ended."""
    return sa_exc.OperationalError("BEGIN IMMEDIATE", None, sqlite3.OperationalError("database is locked"))


# SQLite's messages for the faults that clear by themselves, and how to say each in public.
_SQLITE_TRANSIENT = {
    "database is locked": "the database is locked by another process",
    "database table is locked": "the database is locked by another process",
    "database is busy": "the database is locked by another process",
    "database or disk is full": "the disk is full",
    "disk i/o error": "the disk failed a read or write",
    "attempt to write a readonly database": "the database is read-only",
    "unable to open database file": "the database file cannot be opened",
}
# PostgreSQL SQLSTATEs (whole codes, or their two-character classes) of faults that pass.
_POSTGRES_TRANSIENT = {
    "08": "the database connection failed",
    "53": "the database server is out of resources (disk, memory or connections)",
    "53100": "the database disk is full",
    "57P01": "the database server is shutting down",
    "57P02": "the database server is restarting after a crash",
    "57P03": "the database server is starting up",
    "40001": "the transaction met a concurrent one (serialization failure)",
    "40P01": "the transaction met a concurrent one (deadlock)",
    "55P03": "a lock could not be taken",
    "25006": "the database server takes no writes now (read-only; a failover may be under way)",
}
_OS_TRANSIENT = {errno.ENOSPC: "the disk is full", errno.EROFS: "the file system is read-only",
                 errno.EIO: "the disk failed a read or write", errno.EDQUOT: "the disk quota is used up"}


def transient_reason(exc: BaseException) -> str | None:
    """What passing fault ``exc`` is, in words fit for a public message; None when it is not one."""
    if isinstance(exc, GaveUp):
        return exc.reason
    if isinstance(exc, sa_exc.TimeoutError):
        return "no database connection was free in time"
    if isinstance(exc, sa_exc.DisconnectionError):
        return "the database connection was lost"
    if isinstance(exc, sa_exc.DBAPIError):
        orig = exc.orig
        if type(orig).__module__.startswith("sqlite3"):
            message = str(orig).lower()
            return next((said for known, said in _SQLITE_TRANSIENT.items() if known in message), None)
        if exc.connection_invalidated or isinstance(exc, sa_exc.InterfaceError):
            return "the database connection was lost"
        sqlstate = getattr(orig, "sqlstate", None)
        if sqlstate is None:  # PostgreSQL: refused, closed or reset by the server, below SQL
            return "the database connection failed" if isinstance(exc, sa_exc.OperationalError) else None
        return _POSTGRES_TRANSIENT.get(sqlstate) or _POSTGRES_TRANSIENT.get(sqlstate[:2])
    if isinstance(exc, OSError) and exc.errno in _OS_TRANSIENT:
        return _OS_TRANSIENT[exc.errno]
    return None


def is_transient(exc: BaseException) -> bool:
    return transient_reason(exc) is not None


def public_reason(exc: BaseException) -> str:
    """``exc`` in words for a public message: the transient reason, or only its class for any other
    database error (its text holds the SQL and parameters)."""
    reason = transient_reason(exc)
    if reason is not None:
        return reason
    if isinstance(exc, sa_exc.DBAPIError):
        return f"the database refused the operation ({type(exc.orig).__name__})"
    if isinstance(exc, sa_exc.SQLAlchemyError):
        return f"a database error ({type(exc).__name__})"
    return f"{type(exc).__name__}: {exc}"


class GaveUp(Exception):
    """A write kept meeting a transient fault for longer than its budget."""

    def __init__(self, what: str, reason: str, seconds: float):
        super().__init__(f"{what}: {reason}, for {seconds:.0f} s")
        self.reason = reason


def retry_transient(operation: Callable[[], T], *, what: str, budget_seconds: float,
                    stop: threading.Event | None = None, first_delay: float = 0.05, max_delay: float = 2.0) -> T:
    """``operation()``, retried with exponential backoff while it fails with a transient fault, for up to
    ``budget_seconds`` (or until ``stop`` is set); then ``GaveUp``. Any other error is raised at once.

    Each try is a whole transaction: one that failed was rolled back, so trying again writes it once.
    """
    started = time.monotonic()
    delay = first_delay
    while True:
        try:
            return operation()
        except Exception as exc:
            reason = transient_reason(exc)
            if reason is None:
                raise
            waited = time.monotonic() - started
            if waited + delay > budget_seconds or (stop is not None and stop.is_set()):
                raise GaveUp(what, reason, waited) from exc
            log.warning("%s: %s; retrying in %.2f s", what, reason, delay)
            if stop is not None:
                stop.wait(delay)
            else:
                time.sleep(delay)
            delay = min(delay * 2, max_delay)
