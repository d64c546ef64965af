"""Whether the database can be read and written now: what ``/healthz`` reports.

A probe that only reads would call a full disk, a read-only file system, a standby server or a lock
held from outside healthy, while every write fails. So the probe writes: it rewrites the one row of
``health_probe``. Descriptions are public: no SQL, no paths.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import text, update
from sqlalchemy.engine import make_url

from rltrain_service.db.engine import Database
from rltrain_service.db.faults import public_reason, transient_reason
from rltrain_service.db.models import HealthProbe, utcnow

MIN_FREE_BYTES = 16 * 2**20  # below this, SQLite writes (a checkpoint, a WAL checkpoint) start failing


@dataclass(frozen=True)
class DatabaseHealth:
    state: str  # ok | unreachable | unwritable
    problem: str | None = None

    @property
    def ok(self) -> bool:
        return self.state == "ok"


def check_database(db: Database) -> DatabaseHealth:
    try:
        with db.read_connection() as connection:
            connection.execute(text("SELECT 1"))
    except Exception as exc:
        return DatabaseHealth("unreachable", transient_reason(exc) or public_reason(exc))
    try:
        problem = _write_problem(db)
    except Exception as exc:
        return DatabaseHealth("unwritable", transient_reason(exc) or public_reason(exc))
    return DatabaseHealth("ok") if problem is None else DatabaseHealth("unwritable", problem)


def _write_problem(db: Database) -> str | None:
    database = make_url(db.url).database
    if db.is_sqlite and database and database != ":memory:" and \
            shutil.disk_usage(Path(database).parent).free < MIN_FREE_BYTES:
        return "the disk is full"
    with db.write() as session:
        session.execute(update(HealthProbe).where(HealthProbe.id == 1).values(checked_at=utcnow()))
    return None
