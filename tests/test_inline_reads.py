"""The API's reads in the event loop (api/inline.py): the same answers as the plain thread path, a fall back
to a thread when SQLite is locked, and never a write; on PostgreSQL, reads that leave the loop free while
they wait for the server."""

from __future__ import annotations

import asyncio
import sqlite3
import threading

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url
from starlette.websockets import WebSocketDisconnect

from rltrain_service.api.app import create_app
from rltrain_service.api.inline import read_in_loop
from rltrain_service.auth import create_key
from rltrain_service.db.engine import Database
from rltrain_service.jobs import store
from rltrain_service.settings import Settings
from tests.factories import gridworld_spec
from tests.loop_watch import with_ticker

API = "/api/v1"


def _answers(settings: Settings, key: str) -> tuple[dict, int]:
    with TestClient(create_app(settings), headers={"Authorization": f"Bearer {key}"}) as client:
        job = client.post(f"{API}/jobs", json=gridworld_spec()).json()
        read = client.get(f"{API}/jobs/{job['id']}")
        missing = client.get(f"{API}/jobs/job_nosuchjob")
        bad_key = client.get(f"{API}/jobs/{job['id']}", headers={"Authorization": "Bearer rlt_wrong"})
        assert read.status_code == 200
        with client.websocket_connect(f"{API}/jobs/{job['id']}/events?after=0") as ws:
            first = ws.receive_json()
        with client.websocket_connect(f"{API}/jobs/job_nosuchjob/events") as ws, \
                pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        body = read.json()
        return ({k: v for k, v in body.items() if k not in ("id", "created_at")}
                | {"missing": missing.json(), "bad_key": bad_key.json(),
                   "socket_first": {k: first[k] for k in ("seq", "type")} | {"status": first["data"]["status"]},
                   "socket_missing": closed.value.code}, body["progress"]["timesteps"])


def test_reads_in_the_loop_answer_as_the_thread_path_does(tmp_path, database_url, monkeypatch):
    """GET /jobs/{id} with a stored key, a missing job and a bad key, and the job's events socket: the same
    answers whichever path reads: in the loop (SQLite's inline connections, PostgreSQL's asynchronous ones)
    or in a thread."""
    settings = Settings(data_dir=tmp_path, database_url=database_url)
    db = Database(database_url)
    key = create_key(db, "erin")[1]
    db.dispose()
    inline, _ = _answers(settings, key)
    monkeypatch.setattr(Database, "reads_inline", property(lambda self: False))
    monkeypatch.setattr(Database, "runs_in_loop", property(lambda self: False))
    threaded, _ = _answers(settings, key)
    assert inline == threaded
    assert inline["missing"]["error"]["code"] == "not_found" and inline["bad_key"]["error"]["code"] == "unauthorized"
    assert inline["socket_first"] == {"seq": 1, "type": "status", "status": "queued"}
    assert inline["socket_missing"] == 4404


def test_a_locked_sqlite_read_waits_in_a_thread_not_in_the_loop(tmp_path):
    """Another connection's exclusive lock makes WAL readers wait: the loop's read gives up within
    milliseconds and the thread waits instead, so the loop keeps running, and the read succeeds once
    the lock is gone."""
    url = f"sqlite:///{tmp_path / 'rltrain.db'}"
    from rltrain_service.db.migrate import upgrade_to_head

    upgrade_to_head(url)
    db = Database(url)
    assert db.reads_inline
    job, _ = store.create_job(db, *_request(tmp_path), owner="erin")
    db.dispose()  # an exclusive lock needs every other connection closed (they open again on use)
    holder = sqlite3.connect(make_url(url).database, isolation_level=None, check_same_thread=False)
    holder.execute("PRAGMA locking_mode=EXCLUSIVE")
    holder.execute("BEGIN EXCLUSIVE")
    holder.execute("UPDATE jobs SET priority = priority")

    async def main() -> tuple[str, float]:
        threading.Timer(0.5, holder.close).start()  # closing the connection gives its lock up
        read, waited, gap = await with_ticker(read_in_loop(db, store.get_job, db, job.id, "erin"))
        assert gap < 0.2, f"the event loop stalled {gap:.3f} s"
        return read.id, waited

    try:
        read_id, waited = asyncio.run(main())
    finally:
        holder.close()
        db.dispose()
    assert read_id == job.id and waited >= 0.4  # it did wait for the lock, in the thread


def test_no_write_inside_inline_reads(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'rltrain.db'}")
    try:
        with db.inline_reads(), pytest.raises(RuntimeError, match="write"), db.write():
            pass
    finally:
        db.dispose()


def _request(tmp_path):
    from rltrain_service.jobs.resolve import resolve_job
    from rltrain_service.spec import JobCreate

    request = JobCreate.model_validate(gridworld_spec())
    return request, resolve_job(request, Settings(data_dir=tmp_path))


@pytest.mark.postgres
def test_a_slow_postgres_read_leaves_the_loop_free_and_uses_no_thread(postgres_db):
    """A read waiting 0.3 s for the server (``pg_sleep``) runs in the loop's own thread, and the loop keeps
    ticking meanwhile: the statement is awaited on an asynchronous connection, not blocking the loop."""
    from sqlalchemy import text

    db = postgres_db
    loop_thread = threading.get_ident()

    def slow_read() -> tuple[int, int]:
        with db.read_connection() as connection:
            connection.execute(text("SELECT pg_sleep(0.3)"))
        with db.read() as session:
            return threading.get_ident(), int(session.execute(text("SELECT 1")).scalar_one())

    (thread, one), waited, gap = asyncio.run(with_ticker(read_in_loop(db, slow_read)))
    assert one == 1 and thread == loop_thread and waited >= 0.3
    assert gap < 0.15, f"the event loop stalled {gap:.3f} s"
