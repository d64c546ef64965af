"""Shared fixtures: a fresh database per test, on SQLite and on the PostgreSQL server of this machine.

PostgreSQL: ``RLTRAIN_TEST_POSTGRES_URL`` (default the local server's ``test`` database). Each test gets
its own schema, dropped afterwards. When the server is unreachable the PostgreSQL cases are skipped
locally, and fail under CI (``CI=true``), where the server is part of the machine.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator

import pytest
from sqlalchemy import create_engine, text

from rltrain_service.db.engine import Database
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.settings import Settings

POSTGRES_URL = os.environ.get("RLTRAIN_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def _postgres_schema_url() -> Iterator[str]:
    schema = f"t_{secrets.token_hex(6)}"
    try:
        admin = create_engine(POSTGRES_URL, isolation_level="AUTOCOMMIT", pool_pre_ping=True)
        with admin.connect() as conn:
            conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    except Exception as exc:  # the server is not there
        if os.environ.get("CI"):
            raise
        pytest.skip(f"PostgreSQL not reachable at {POSTGRES_URL}: {exc}")
    sep = "&" if "?" in POSTGRES_URL else "?"
    try:
        yield f"{POSTGRES_URL}{sep}options=-csearch_path%3D{schema}"
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()


@pytest.fixture(autouse=True)
def isolated_data_dir(tmp_path_factory, monkeypatch):
    """Every test gets its own RLTRAIN_DATA_DIR: no test reads or writes this user's real data dir (its
    database or its API key file), whatever the machine."""
    monkeypatch.setenv("RLTRAIN_DATA_DIR", str(tmp_path_factory.mktemp("data-dir")))
    for variable in ("RLTRAIN_API_KEY", "RLTRAIN_API_URL", "RLTRAIN_DATABASE_URL"):
        monkeypatch.delenv(variable, raising=False)


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request, tmp_path) -> Iterator[str]:
    """A migrated, empty database: SQLite under tmp_path, or a fresh PostgreSQL schema."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'rltrain.db'}"
        upgrade_to_head(url)
        yield url
        return
    generator = _postgres_schema_url()
    url = next(generator)
    upgrade_to_head(url)
    yield url
    generator.close()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def unmigrated_database_url(request, tmp_path) -> Iterator[str]:
    """An empty database with no schema yet, for migration tests: SQLite under tmp_path, or a fresh
    PostgreSQL schema."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'old.db'}"
        return
    generator = _postgres_schema_url()
    yield next(generator)
    generator.close()


@pytest.fixture
def settings(tmp_path, database_url) -> Settings:
    return Settings(
        data_dir=tmp_path,
        database_url=database_url,
        poll_interval=0.05,
        heartbeat_interval=0.2,
        metrics_flush_interval=0.1,
        events_poll_interval=0.05,
    )


@pytest.fixture
def db(settings) -> Iterator[Database]:
    database = Database(settings.resolved_database_url())
    yield database
    database.dispose()


@pytest.fixture
def postgres_db() -> Iterator[Database]:
    """A Database on a fresh, migrated PostgreSQL schema, for tests of PostgreSQL's own paths."""
    schemas = _postgres_schema_url()
    url = next(schemas)
    upgrade_to_head(url)
    database = Database(url)
    yield database
    database.dispose()
    schemas.close()


@pytest.fixture
def app(settings):
    from rltrain_service.api.app import create_app

    return create_app(settings)


@pytest.fixture
def api_key(db) -> str:
    """A real API key for user ``alice``."""
    from rltrain_service.auth import create_key

    return create_key(db, "alice")[1]


@pytest.fixture
def api(app, api_key):
    """Starlette's TestClient over the real app (lifespan included), sending alice's key."""
    from fastapi.testclient import TestClient

    with TestClient(app, headers={"Authorization": f"Bearer {api_key}"}) as client:
        yield client


@pytest.fixture
def run_queue(settings):
    """Run every queued job to the end with a real Worker in this process; returns how many ran."""
    from rltrain_service.worker.runner import Worker

    def run() -> int:
        worker = Worker(settings, name="test-worker")
        count = 0
        try:
            while worker.run_one():
                count += 1
        finally:
            worker.db.dispose()
        return count

    return run
