"""Storage faults injected where the database driver meets the disk (mounts are not allowed here): a
statement fails as the driver fails it when the disk is full, the file system is read-only, or the
server goes away, so everything above the driver (SQLAlchemy, the service) meets the real exception."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from sqlalchemy import Engine, event

from rltrain_service.db.engine import Database


def _driver_error(engine: Engine, kind: str) -> Exception:
    if engine.dialect.name == "sqlite":
        message = {"disk_full": "database or disk is full", "read_only": "attempt to write a readonly database",
                   "blob_too_big": "string or blob too big"}[kind]
        return (sqlite3.DataError if kind == "blob_too_big" else sqlite3.OperationalError)(message)
    import psycopg

    return {"disk_full": psycopg.errors.DiskFull("could not extend file: No space left on device"),
            "read_only": psycopg.errors.ReadOnlySqlTransaction("cannot execute INSERT in a read-only transaction"),
            "blob_too_big": psycopg.errors.ProgramLimitExceeded("value too large")}[kind]


def is_write(statement: str) -> bool:
    return statement.lstrip().split(None, 1)[0].upper() in ("INSERT", "UPDATE", "DELETE", "PRAGMA")


@contextmanager
def failing_statements(target: Engine | Database, kind: str = "disk_full",
                       when: Callable[[str], bool] = is_write) -> Iterator[threading.Event]:
    """While the yielded event is set (it starts set), every statement ``when`` picks fails with the
    driver's own ``kind`` error, on the engine or on every engine of the Database (a full disk fails
    every connection to the file). Clear the event to end the fault."""
    engines = target.engines if isinstance(target, Database) else (target,)
    active = threading.Event()
    active.set()

    def before(conn, cursor, statement, parameters, context, executemany):
        if active.is_set() and when(statement):
            raise _driver_error(engines[0], kind)

    for engine in engines:
        event.listen(engine, "before_cursor_execute", before)
    try:
        yield active
    finally:
        for engine in engines:
            event.remove(engine, "before_cursor_execute", before)


@contextmanager
def lost_commit_answers(engine: Engine, every: int) -> Iterator[list[int]]:
    """Every ``every``-th commit lands, and then fails as if the connection dropped before the answer
    came back (the driver's own error): the writer cannot tell it landed. Yields the count of lost answers."""
    lost = [0]
    commits = [0]
    original = engine.dialect.do_commit

    def do_commit(dbapi_connection):
        original(dbapi_connection)
        commits[0] += 1
        if commits[0] % every == 0:
            lost[0] += 1
            if engine.dialect.name == "sqlite":
                raise sqlite3.OperationalError("disk I/O error")
            import psycopg

            raise psycopg.OperationalError("server closed the connection unexpectedly")

    engine.dialect.do_commit = do_commit  # type: ignore[method-assign]
    try:
        yield lost
    finally:
        engine.dialect.do_commit = original  # type: ignore[method-assign]
