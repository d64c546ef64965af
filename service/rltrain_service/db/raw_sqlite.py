"""Core statements run on SQLite's own connection, past SQLAlchemy's execution machinery.

A submission's write transaction holds SQLite's one write lock, which every other API process and every
worker waits for. Run through a SQLAlchemy connection, each of its few statements cost about 200 us of
Python around 50-100 us of SQLite's own work (the statement's cache key, an execution context, a result):
under load a submission held the lock for 1-2 ms, most of it that overhead (docs/benchmarks.md,
twenty-second session). ``scalar`` and ``execute_many`` run the same Core statement, compiled once for the
connection's dialect, on the sqlite3 connection underneath, with each parameter converted by its
column type's own bind processor (what SQLAlchemy itself would send), inside the same transaction.

On any other backend, with ``PLAIN`` set, or where something listens to the engine's statements (a
tracer, a test's injected fault), they run it through the SQLAlchemy connection: that is the readable
reference, and ``tests/test_raw_sqlite.py`` holds the two equal (the same rows stored).

Only statements whose parameters are all plain values fit (no expanding ``IN``, no SQL-side or callable
Python defaults): ``RawStatement`` refuses the others when it is built, not when it runs.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, cast

from sqlalchemy import Connection
from sqlalchemy.engine import Dialect
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session
from sqlalchemy.sql.compiler import SQLCompiler
from sqlalchemy.sql.elements import ClauseElement
from sqlalchemy.sql.expression import Executable

#: Run every statement through SQLAlchemy's connection (the reference path; tests switch it on).
PLAIN = False

_REQUIRED = object()
#: session.info key: (the transaction, its innermost savepoint, their connection, the sqlite3 connection or
#: None) of the last call.
_HELD = "rltrain.raw_sqlite"


class RawStatement:
    """One Core statement compiled for one SQLite dialect: its SQL and, per ``?`` in order, where the
    value comes from (the call's parameters, or a value fixed in the statement) and how it is converted."""

    def __init__(self, statement: Executable, dialect: Dialect, column_keys: Sequence[str] | None = None):
        compiled = cast(SQLCompiler, cast(ClauseElement, statement).compile(
            dialect=dialect, column_keys=list(column_keys) if column_keys else None))
        if not compiled.positional or compiled.positiontup is None:
            raise ValueError("RawStatement needs SQLite's positional parameters")
        defaults: dict[str, Any] = {}
        for column in getattr(compiled, "insert_prefetch", ()):  # Python-side defaults of an INSERT
            if column.default is None or not column.default.is_scalar:
                raise ValueError(f"column {column.key!r} has a default that is not a plain value")
            defaults[column.key] = column.default.arg
        self.sql = str(compiled)
        self._parameters: list[tuple[str, Any, Callable[[Any], Any] | None]] = []
        for name in compiled.positiontup:
            bind = compiled.binds[name]
            if bind.expanding or bind.callable is not None:
                raise ValueError(f"parameter {name!r} is expanding or computed: run it through SQLAlchemy")
            if name in defaults:
                fixed = defaults[name]
            elif bind.required:
                fixed = _REQUIRED
            else:
                fixed = bind.value
            self._parameters.append((name, fixed, bind.type.dialect_impl(dialect).bind_processor(dialect)))

    def parameters(self, values: Mapping[str, Any]) -> tuple[Any, ...]:
        converted = []
        for name, fixed, process in self._parameters:
            value = values[name] if fixed is _REQUIRED or name in values else fixed
            converted.append(process(value) if process is not None else value)
        return tuple(converted)


_COMPILED: dict[tuple[int, int, tuple[str, ...] | None], tuple[Executable, RawStatement]] = {}


def _raw(connection: Connection, statement: Executable, column_keys: Sequence[str] | None) -> RawStatement:
    key = (id(statement), id(connection.dialect), tuple(column_keys) if column_keys is not None else None)
    entry = _COMPILED.get(key)
    if entry is None or entry[0] is not statement:  # (an id reused by another statement: compile again)
        entry = _COMPILED[key] = (statement, RawStatement(statement, connection.dialect, column_keys))
    return entry[1]


def _watched(connection: Connection) -> bool:
    """Whether something listens to this connection's statements (a tracer such as OpenTelemetry's
    SQLAlchemy instrumentation, a test's injected fault): then every statement goes through SQLAlchemy,
    so that it sees them all."""
    dispatch = connection.dispatch
    return bool(dispatch.before_cursor_execute or dispatch.after_cursor_execute)


def _driver(session: Session) -> tuple[Connection, sqlite3.Connection | None]:
    """The session's connection, and the sqlite3 connection under it where the raw path may run."""
    if session.new or session.dirty or session.deleted:
        session.flush()  # what SQLAlchemy's own execute would do first (autoflush)
    # ``session.connection()`` costs more than a statement, so its answer is kept for the rest of the
    # transaction; but a savepoint (``begin_nested``) is only emitted when it is called, so not past one.
    held = session.info.get(_HELD)
    if held is not None and held[0] is session.get_transaction() and held[1] is session.get_nested_transaction():
        return held[2], held[3]
    connection = session.connection()  # begins the transaction (or emits the savepoint) if not yet begun
    raw = None if PLAIN or connection.dialect.name != "sqlite" or _watched(connection) else (
        connection.connection.driver_connection)
    session.info[_HELD] = (session.get_transaction(), session.get_nested_transaction(), connection, raw)
    return connection, raw


def scalar(session: Session, statement: Executable, values: Mapping[str, Any],
           column_keys: Sequence[str] | None = None) -> Any:
    """The first column of the first row ``statement`` returns with ``values`` (None without a row), run
    in ``session``'s transaction; ``column_keys``: the columns an INSERT's ``values`` give. Only for
    results that need no conversion (integers, counts, keys)."""
    connection, raw = _driver(session)
    if raw is None:
        return connection.execute(statement, dict(values)).scalar()
    compiled = _raw(connection, statement, column_keys)
    parameters = compiled.parameters(values)
    try:
        row = raw.execute(compiled.sql, parameters).fetchone()
    except sqlite3.Error as exc:
        raise DBAPIError.instance(compiled.sql, parameters, exc, sqlite3.Error) from exc
    return None if row is None else row[0]


def execute_many(session: Session, statement: Executable, rows: Iterable[Mapping[str, Any]],
                 column_keys: Sequence[str]) -> None:
    """``statement`` once per row (an executemany) in ``session``'s transaction; every row gives exactly
    ``column_keys``."""
    rows = list(rows)
    if not rows:
        return
    connection, raw = _driver(session)
    if raw is None:
        connection.execute(statement, [dict(row) for row in rows])
        return
    compiled = _raw(connection, statement, column_keys)
    parameters = [compiled.parameters(row) for row in rows]
    try:
        raw.executemany(compiled.sql, parameters)
    except sqlite3.Error as exc:
        raise DBAPIError.instance(compiled.sql, parameters, exc, sqlite3.Error) from exc
