"""Transient storage faults never fail a job, and the API answers them with 503 and Retry-After.

Real faults where they can be made here (a SQLite lock held by another process's connection past the
lock timeout, PostgreSQL backends terminated mid-write); a full disk and a read-only file system are
injected where the driver meets the disk (tests/faults.py), since mounts are not allowed.
"""

from __future__ import annotations

import http.client
import json
import sqlite3
import threading
import time
from collections import Counter

import httpx
import pytest
import uvicorn
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select, text
from sqlalchemy.engine import make_url

from rltrain_service.auth import create_key
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Event, Job
from rltrain_service.worker.runner import Worker
from tests.factories import add_job, gridworld_spec
from tests.faults import failing_statements
from tests.serving import free_port

API = "/api/v1"
LONG_JOB = {"total_episodes": 3000, "checkpoint": {"every_timesteps": 2000, "keep_last": 2}}


def _job(db: Database, job_id: str) -> Job:
    with db.read() as session:
        return session.scalar(select(Job).where(Job.id == job_id))


def _episode_metrics(db: Database, job_id: str) -> list[int]:
    with db.read() as session:
        rows = session.scalars(select(Event).where(Event.job_id == job_id, Event.type == "metric",
                                                   Event.kind == "episode", Event.superseded.is_(False)))
        return [e.episode for e in rows]


def _wait_for_progress(db: Database, job_id: str, timesteps: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while _job(db, job_id).progress_timesteps < timesteps:
        assert time.monotonic() < deadline, "the job made no progress"
        time.sleep(0.02)


class _Running:
    """A real worker's claim loop (``Worker.run``) in a thread, stopped once the job has ended."""

    def __init__(self, settings, db: Database, job_id: str):
        self.db, self.job_id = db, job_id
        self.shutdown = threading.Event()
        self.worker = Worker(settings, self.shutdown, name="w")
        self.thread = threading.Thread(target=self.worker.run)
        self.thread.start()

    def finish(self, timeout: float = 120) -> Job:
        deadline = time.monotonic() + timeout
        try:
            while (job := _job(self.db, self.job_id)).status not in ("succeeded", "failed", "cancelled"):
                assert time.monotonic() < deadline, f"the job is still {job.status}"
                time.sleep(0.05)
        finally:
            self.shutdown.set()
            self.thread.join(30)
        return job


def _terminate_backends(url: str, keep_going, every: float) -> int:
    """Terminate every other backend of the database every ``every`` seconds while ``keep_going()``, as a
    restart or a failover does again and again; how many were terminated."""
    killer = create_engine(url, isolation_level="AUTOCOMMIT")
    terminated = 0
    with killer.connect() as conn:
        while keep_going():
            terminated += sum(conn.execute(text(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE datname = current_database() AND pid <> pg_backend_pid()")).scalars())
            time.sleep(every)
    killer.dispose()
    return terminated


def _recorded_statuses(app) -> list[int]:
    """The status code of every response ``app`` gives from now on."""
    statuses: list[int] = []

    @app.middleware("http")
    async def record(request, call_next):
        response = await call_next(request)
        statuses.append(response.status_code)
        return response

    return statuses


def _assert_history_reads_as_one_run(db: Database, job_id: str) -> None:
    episodes = _episode_metrics(db, job_id)
    duplicated = [e for e, n in Counter(episodes).items() if n > 1]
    assert not duplicated, f"episodes recorded twice: {duplicated[:10]}"
    assert sorted(episodes) == list(range(1, len(episodes) + 1))


SQLITE_ONLY = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
POSTGRES_ONLY = pytest.mark.parametrize("database_url", [pytest.param("postgres", marks=pytest.mark.postgres)],
                                        indirect=True)


@SQLITE_ONLY
def test_a_lock_held_from_outside_past_the_lock_timeout_does_not_fail_the_job(settings, db):
    settings = settings.model_copy(update={"database_lock_timeout": 0.3})
    job = add_job(db, **LONG_JOB)
    running = _Running(settings, db, job.id)
    _wait_for_progress(db, job.id, 1000)
    outside = sqlite3.connect(make_url(settings.resolved_database_url()).database, isolation_level=None)
    outside.execute("BEGIN IMMEDIATE")  # another process's write lock, held 10x past the timeout
    time.sleep(3.0)
    outside.execute("ROLLBACK")
    outside.close()
    finished = running.finish()
    assert finished.status == "succeeded", (finished.error_code, finished.error_message)
    _assert_history_reads_as_one_run(db, job.id)


@SQLITE_ONLY
def test_the_api_answers_503_with_retry_after_while_the_lock_is_held(tmp_path, database_url, db):
    from rltrain_service.api.app import create_app
    from rltrain_service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, database_url=database_url, database_lock_timeout=0.5))
    key = create_key(db, "fay")[1]
    with TestClient(app, headers={"Authorization": f"Bearer {key}"}) as client:
        outside = sqlite3.connect(make_url(database_url).database, isolation_level=None)
        outside.execute("BEGIN IMMEDIATE")
        try:
            started = time.monotonic()
            reply = client.post(f"{API}/jobs", json=gridworld_spec())
            assert time.monotonic() - started < 5
            assert reply.status_code == 503 and reply.headers["retry-after"] == "1"
            error = reply.json()["error"]
            assert error["code"] == "database_unavailable" and "locked" in error["message"]
            health = client.get("/healthz")
            assert health.status_code == 503 and health.json()["database"] == "unwritable"
        finally:
            outside.execute("ROLLBACK")
            outside.close()
        assert client.post(f"{API}/jobs", json=gridworld_spec()).status_code == 201
        assert client.get("/healthz").json() == {"status": "ok", "database": "ok", "problem": None, "auth": True}


@pytest.mark.parametrize("kind", ["disk_full", "read_only"])
def test_a_full_or_read_only_disk_mid_training_does_not_fail_the_job(settings, db, kind):
    job = add_job(db, **LONG_JOB)
    running = _Running(settings, db, job.id)
    _wait_for_progress(db, job.id, 1000)
    with failing_statements(running.worker.db, kind):
        time.sleep(2.0)
        assert _job(db, job.id).status == "running"
    finished = running.finish()
    assert finished.status == "succeeded", (finished.error_code, finished.error_message)
    _assert_history_reads_as_one_run(db, job.id)


def test_a_fault_past_the_lease_hands_the_job_back_and_it_resumes_from_its_checkpoint(settings, db):
    settings = settings.model_copy(update={"lease_seconds": 1.0})
    job = add_job(db, **LONG_JOB)
    running = _Running(settings, db, job.id)
    _wait_for_progress(db, job.id, 2500)  # past the first periodic checkpoint
    with failing_statements(running.worker.db, "disk_full"):
        time.sleep(3.0)  # the writes give up after a lease; so does the hand-back
    finished = running.finish()
    assert finished.status == "succeeded", (finished.error_code, finished.error_message)
    assert finished.attempts >= 2 and finished.last_resume["checkpoint_id"] is not None
    assert finished.last_resume["timestep"] >= 2000
    _assert_history_reads_as_one_run(db, job.id)


def test_a_write_the_database_refuses_for_good_fails_with_storage_error_and_no_sql(settings, db):
    job = add_job(db, **LONG_JOB)
    running = _Running(settings, db, job.id)
    with failing_statements(running.worker.db, "blob_too_big", when=lambda s: "INTO checkpoint_blobs" in s):
        finished = running.finish()
    assert finished.status == "failed" and finished.error_code == "storage_error"
    for leak in ("INSERT", "[SQL", "checkpoint_blobs", "parameters", "/"):
        assert leak not in finished.error_message, finished.error_message


@POSTGRES_ONLY
def test_postgres_backends_terminated_mid_write_never_fail_the_job(settings, db):
    job = add_job(db, **LONG_JOB)
    running = _Running(settings, db, job.id)
    _wait_for_progress(db, job.id, 1000)
    deadline = time.monotonic() + 3.0
    terminated = _terminate_backends(settings.resolved_database_url(), lambda: time.monotonic() < deadline, 0.25)
    finished = running.finish()
    assert terminated > 0
    assert finished.status == "succeeded", (finished.error_code, finished.error_message)


class _ServerThread:
    """The real app under a real uvicorn server, in this process (so a fault can be injected into it)."""

    def __init__(self, app):
        self.port = free_port()
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> _ServerThread:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        return self

    def __exit__(self, *_: object) -> None:
        self.server.should_exit = True
        self.thread.join(10)


def test_a_storage_fault_is_a_503_the_connection_survives_and_the_sdk_retries(tmp_path, database_url, db):
    from rltrain import Client
    from rltrain_service.api.app import create_app
    from rltrain_service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, database_url=database_url))
    key = create_key(db, "gus")[1]
    headers = {"Authorization": f"Bearer {key}", "Content-Type": "application/json"}
    with _ServerThread(app) as running:
        connection = http.client.HTTPConnection("127.0.0.1", running.port, timeout=10)
        connection.request("GET", "/healthz")
        assert connection.getresponse().read() and connection.sock is not None
        socket_before = connection.sock
        with failing_statements(app.state.db, "disk_full"):
            connection.request("POST", f"{API}/jobs", body=json.dumps(gridworld_spec()), headers=headers)
            reply = connection.getresponse()
            body = json.loads(reply.read())
            assert reply.status == 503 and reply.getheader("Retry-After") == "1"
            assert body["error"]["code"] == "database_unavailable" and "disk is full" in body["error"]["message"]
            for leak in ("INSERT", "SQL", "/"):
                assert leak not in body["error"]["message"]
            connection.request("GET", "/healthz")
            health = connection.getresponse()
            assert health.status == 503 and json.loads(health.read())["database"] == "unwritable"
        connection.request("GET", f"{API}/jobs", headers=headers)  # the same keep-alive connection
        after = connection.getresponse()
        assert after.status == 200 and after.read()
        assert connection.sock is socket_before
        connection.close()

        with failing_statements(app.state.db, "disk_full") as fault:
            threading.Timer(1.5, fault.clear).start()
            with Client(f"http://127.0.0.1:{running.port}", api_key=key, max_retries=10) as client:
                job = client.submit(**gridworld_spec())  # answered 503 until the fault clears, then created
            assert job.status == "queued"


@POSTGRES_ONLY
def test_clients_see_only_503s_while_postgres_backends_are_terminated_and_every_job_is_created_once(
        tmp_path, database_url, db):
    """As a restart or a failover does to the API's connections: every SDK submission (with retries and
    idempotency keys) lands exactly once; nothing is answered 500."""
    from concurrent.futures import ThreadPoolExecutor

    from rltrain import Client
    from rltrain_service.api.app import create_app
    from rltrain_service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, database_url=database_url, max_active_jobs_per_user=1000,
                              max_submissions_per_minute=1000))
    key = create_key(db, "hal")[1]
    statuses = _recorded_statuses(app)

    with _ServerThread(app) as running:
        url = f"http://127.0.0.1:{running.port}"
        stop = threading.Event()

        def terminate_backends() -> int:
            return _terminate_backends(database_url, lambda: not stop.is_set(), 0.2)

        def submit_five(i: int) -> list[str]:
            with Client(url, api_key=key, max_retries=20) as client:
                return [client.submit(**gridworld_spec(seed=i * 10 + j)).id for j in range(5)]

        with ThreadPoolExecutor(1) as killer_pool:
            killed = killer_pool.submit(terminate_backends)
            with ThreadPoolExecutor(6) as users:
                ids = [job_id for batch in users.map(submit_five, range(6)) for job_id in batch]
            stop.set()
            assert killed.result() > 0
    assert len(set(ids)) == 30
    with db.read() as session:
        stored = session.scalars(select(Job.id).where(Job.owner == "hal")).all()
    assert sorted(stored) == sorted(ids)  # each created exactly once
    assert 500 not in statuses and set(statuses) <= {200, 201, 503}, Counter(statuses)


def _restart_postgres() -> float:
    """Restart this machine's PostgreSQL server (as a deploy or a failover does); seconds it took."""
    import glob
    import os
    import shutil
    import subprocess

    if shutil.which("pg_ctlcluster") is None or os.geteuid() != 0:
        if os.environ.get("CI"):
            raise AssertionError("CI must be able to restart the local PostgreSQL (pg_ctlcluster, as root)")
        pytest.skip("this machine cannot restart its PostgreSQL server")
    version = os.path.basename(sorted(glob.glob("/etc/postgresql/*"))[-1])
    started = time.monotonic()
    try:
        subprocess.run(["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", "restart", "-m", "fast"],
                       check=True, timeout=60, capture_output=True)
    finally:  # whatever happened, leave the server running for the tests after this one
        subprocess.run(["pg_ctlcluster", "--skip-systemctl-redirect", version, "main", "start"],
                       timeout=60, capture_output=True)
    return time.monotonic() - started


@POSTGRES_ONLY
@pytest.mark.timeout(240)
def test_a_postgres_restart_under_load_loses_nothing_and_the_service_recovers_by_itself(
        settings, tmp_path, database_url, db):
    """A real restart of the PostgreSQL server while a worker trains and clients submit and read: clients
    get 503s (never a 500) and their submissions land once each, the API is healthy again within 10 s
    without being touched, and the running job ends succeeded with one run's history."""
    from rltrain import Client
    from rltrain_service.api.app import create_app

    app = create_app(settings.model_copy(update={"max_active_jobs_per_user": 1000,
                                                 "max_submissions_per_minute": 1000}))
    key = create_key(db, "ivy")[1]
    statuses = _recorded_statuses(app)

    job = add_job(db, owner="ivy", **LONG_JOB)
    running = _Running(settings, db, job.id)
    _wait_for_progress(db, job.id, 1000)
    with _ServerThread(app) as server:
        url = f"http://127.0.0.1:{server.port}"
        stop = threading.Event()
        submitted: list[str] = []
        failures: list[BaseException] = []

        def user() -> None:
            try:
                with Client(url, api_key=key, max_retries=30, timeout=10) as client:
                    while not stop.is_set():
                        submitted.append(client.submit(**gridworld_spec(seed=len(submitted))).id)
                        client.get(job.id)
            except BaseException as exc:  # noqa: BLE001 - reported below
                failures.append(exc)

        users = [threading.Thread(target=user) for _ in range(3)]
        for thread in users:
            thread.start()
        time.sleep(1.0)
        took = _restart_postgres()
        restarted = time.monotonic()
        with httpx.Client(base_url=url, timeout=5) as probe:
            while probe.get("/healthz").status_code != 200:
                assert time.monotonic() - restarted < 10, "the API did not recover within 10 s"
                time.sleep(0.1)
        time.sleep(1.0)
        stop.set()
        for thread in users:
            thread.join(60)
    finished = running.finish()
    assert not failures, failures
    assert took < 30
    assert 500 not in statuses and 503 in statuses, Counter(statuses)
    with db.read() as session:
        stored = session.scalars(select(Job.id).where(Job.owner == "ivy", Job.id != job.id)).all()
    assert sorted(stored) == sorted(submitted)  # each submission created exactly one job
    assert finished.status == "succeeded", (finished.error_code, finished.error_message)
    _assert_history_reads_as_one_run(db, job.id)


def test_a_write_whose_commit_answer_was_lost_is_not_made_twice(settings, db):
    """The connection drops as a write commits (it landed; the worker cannot know): the retry finds the
    write's id on the job and writes nothing again, so no metric, checkpoint or status event is doubled."""
    from tests.faults import lost_commit_answers

    job = add_job(db, **LONG_JOB)
    running = _Running(settings, db, job.id)
    _wait_for_progress(db, job.id, 200)  # claimed: from here on the worker writes metrics and checkpoints
    with lost_commit_answers(running.worker.db.engine, every=3) as lost:
        finished = running.finish()
    assert lost[0] >= 3
    assert finished.status == "succeeded", (finished.error_code, finished.error_message)
    _assert_history_reads_as_one_run(db, job.id)
    with db.read() as session:
        kinds = [e.data["kind"] for e in session.scalars(select(Event).where(
            Event.job_id == job.id, Event.type == "checkpoint"))]
        statuses = [e.data["status"] for e in session.scalars(select(Event).where(
            Event.job_id == job.id, Event.type == "status"))]
    assert kinds.count("final") == 1
    assert statuses == ["queued", "running", "succeeded"]
