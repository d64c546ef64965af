"""PostgreSQL's connection budget: what a process may open, and the warning ``serve`` and ``worker`` give
when the worst case could pass the server's ``max_connections``."""

from __future__ import annotations

import pytest
from sqlalchemy import text

from rltrain_service.db.connections import api_process_bound, capacity_warning, pool_bound, worker_process_bound
from rltrain_service.db.engine import Database
from rltrain_service.settings import Settings
from tests.conftest import _postgres_schema_url
from tests.serving import start_server

pytestmark = pytest.mark.postgres

_ALLOWED = text("SELECT current_setting('max_connections')::int - "
                "current_setting('superuser_reserved_connections')::int")


@pytest.mark.parametrize("sizes", [None, (2, 1)])
def test_a_pool_opens_no_more_than_its_bound(postgres_db, sizes):
    """The bound is what the pool really does: that many sessions at once get a connection each, one
    more waits for one to come back; with the defaults, and with the pool settings."""
    if sizes is not None:
        settings = Settings(database_url=postgres_db.url, db_pool_size=sizes[0], db_max_overflow=sizes[1])
        postgres_db = Database.for_settings(settings)
        assert api_process_bound(postgres_db) == 3 * sizes[0] + 2 * sizes[1] + 1
    engine = postgres_db.engine
    bound = pool_bound(engine)
    assert bound == (15 if sizes is None else sum(sizes))
    held = [engine.connect() for _ in range(bound)]
    try:
        assert engine.pool.checkedout() == bound
        engine.pool._timeout = 0.2  # type: ignore[attr-defined]  # the next one would wait 30 s
        with pytest.raises(Exception, match="QueuePool limit"):
            engine.connect()
    finally:
        for connection in held:
            connection.close()
    assert api_process_bound(postgres_db) == sum(pool_bound(e) for e in postgres_db.engines) + 1
    assert worker_process_bound(postgres_db) == bound
    if sizes is not None:
        postgres_db.dispose()


def test_the_warning_says_when_the_worst_case_could_pass_max_connections(postgres_db, tmp_path):
    with postgres_db.engine.connect() as connection:
        allowed = connection.execute(_ALLOWED).scalar_one()
    assert capacity_warning(postgres_db, 1, "1 worker(s)") is None
    warning = capacity_warning(postgres_db, allowed + 1, "9 API process(es) and 2 worker(s)")
    assert warning is not None and f"up to {allowed + 1} PostgreSQL connections" in warning
    assert f"the server allows {allowed}" in warning and "9 API process(es) and 2 worker(s)" in warning
    sqlite = Database(f"sqlite:///{tmp_path / 'rltrain.db'}")
    try:
        assert capacity_warning(sqlite, 10**6, "any") is None
    finally:
        sqlite.dispose()


def test_serve_warns_at_start_when_its_processes_could_pass_max_connections(tmp_path):
    schemas = _postgres_schema_url()
    url = next(schemas)
    probe = Database(url)
    try:
        with probe.engine.connect() as connection:
            allowed = connection.execute(_ALLOWED).scalar_one()
        processes = allowed // api_process_bound(probe) + 1  # one more API process than fits
    finally:
        probe.dispose()
    servers = []
    try:
        small_pools = {"RLTRAIN_DB_POOL_SIZE": "1", "RLTRAIN_DB_MAX_OVERFLOW": "0"}
        for n, name, env in ((1, "one", {}), (processes, "many", {}), (processes, "many-small", small_pools)):
            (tmp_path / name).mkdir()
            servers.append(start_server(tmp_path / name, workers=0, database=url, RLTRAIN_API_PROCESSES=str(n), **env))
            servers[-1].stop()
        one, many, many_small = ((s.data_dir / "serve.log").read_text() for s in servers)
        assert "PostgreSQL connections" not in one, one
        assert f"rltrain: warning: {processes} API process(es) and 0 worker(s) may open up to" in many, many
        assert "PostgreSQL connections" not in many_small, many_small  # 4 connections a process
    finally:
        for server in servers:
            server.stop()
        schemas.close()
