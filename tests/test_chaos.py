"""Nothing lost under real failures: kill -9, SIGSTOP past the lease, SIGTERM, the whole service killed,
and clients retrying through a restart. Each test runs its own ``rltrain serve`` with short leases."""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import threading
import time

import httpx
import pytest
from sqlalchemy import select

from rltrain import Client
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Event, Job
from tests.factories import wait_until
from tests.serving import AUTH, OPERATOR_KEY, start_server

pytestmark = pytest.mark.timeout(300)

FAST_LEASES = {"RLTRAIN_LEASE_SECONDS": "2", "RLTRAIN_MAX_ATTEMPTS": "30"}
DQN = {"agent": "dqn", "env": "CartPole-v1", "seed": 0,
       "hyperparameters": {"learning_starts": 200, "train_freq": 64, "gradient_steps": 8, "hidden_sizes": [32]},
       "eval": {"every_timesteps": 10_000, "episodes": 2}, "checkpoint": {"every_timesteps": 1000, "keep_last": 2}}


def job_row(db: Database, job_id: str) -> Job:
    with db.read() as session:
        return session.scalar(select(Job).where(Job.id == job_id))


def events(db: Database, job_id: str) -> list[Event]:
    with db.read() as session:
        return list(session.scalars(select(Event).where(Event.job_id == job_id).order_by(Event.seq)))


def worker_pid(row: Job) -> int:
    return int(row.worker_id.rsplit(":", 1)[1])


def submit(server, **spec) -> str:
    response = httpx.post(f"{server.url}/api/v1/jobs", json=spec, headers=AUTH)
    assert response.status_code == 201, response.text
    return response.json()["id"]


@pytest.fixture
def server(tmp_path):
    running = start_server(tmp_path, workers=2, **FAST_LEASES)
    yield running
    running.stop()


@pytest.fixture
def db(server):
    database = Database(server.database_url)
    yield database
    database.dispose()


def assert_clean_stream(db, job_id):
    stream = events(db, job_id)
    seqs = [e.seq for e in stream]
    assert seqs == list(range(1, len(seqs) + 1))  # no metric (or any) seq repeats or goes missing
    terminal = [e for e in stream if e.type == "status" and e.data["status"] in ("succeeded", "failed", "cancelled")]
    assert len(terminal) == 1 and terminal[0].data["status"] == "succeeded"
    return stream


def test_kill_9_the_worker_ten_times_and_the_job_still_succeeds(server, db):
    # A budget the ten attempts cannot finish: each runs at most ~1,000 steps plus half a second.
    job_id = submit(server, total_timesteps=100_000, **DQN)
    rng = random.Random(0)
    reached = 0
    for kill in range(10):
        # each attempt gets past one more checkpoint, then dies at a random moment after that
        wait_until(lambda k=kill, r0=reached: (r := job_row(db, job_id)).status == "running"
                   and r.attempts == k + 1 and r.progress_timesteps >= r0 + 1000 and r)
        time.sleep(rng.uniform(0.0, 0.5))
        row = job_row(db, job_id)
        assert row.status == "running" and row.attempts == kill + 1, (row.status, row.attempts)
        reached = row.progress_timesteps
        os.kill(worker_pid(row), signal.SIGKILL)
    done = wait_until(lambda: (r := job_row(db, job_id)).status == "succeeded" and r, timeout=240)
    assert done.attempts == 11 and done.progress_timesteps >= 100_000
    stream = assert_clean_stream(db, job_id)
    resumed = [int(e.data["message"].rsplit(" ", 1)[1]) for e in stream
               if e.type == "log" and "resumes from checkpoint" in e.data["message"]]
    assert len(resumed) >= 5 and all(t > 0 for t in resumed)  # never back to zero
    assert resumed == sorted(resumed)


def test_sigstop_past_the_lease_fences_off_the_stale_worker(server, db):
    job_id = submit(server, total_timesteps=20_000, **DQN)
    row = wait_until(lambda: (r := job_row(db, job_id)).status == "running" and r.progress_timesteps > 500 and r)
    stale = worker_pid(row)
    # SQLite has one write lock: a process frozen inside a write transaction would stall every writer
    # until it wakes. Freeze the worker at a moment it holds no lock, as a worker lost between writes.
    for _ in range(100):
        os.kill(stale, signal.SIGSTOP)
        time.sleep(0.05)
        probe = sqlite3.connect(server.data_dir / "rltrain.db", timeout=0.2, isolation_level=None)
        try:
            probe.execute("BEGIN IMMEDIATE")
            probe.execute("ROLLBACK")
            break
        except sqlite3.OperationalError:
            os.kill(stale, signal.SIGCONT)
            time.sleep(0.05)
        finally:
            probe.close()
    try:
        wait_until(lambda: (r := job_row(db, job_id)).attempts == 2 and r.status == "running" and r, timeout=30)
    finally:
        os.kill(stale, signal.SIGCONT)
    done = wait_until(lambda: (r := job_row(db, job_id)).status == "succeeded" and r, timeout=120)
    assert done.attempts == 2
    assert_clean_stream(db, job_id)  # exactly one attempt finished it
    log = (server.data_dir / "serve.log").read_text()
    assert "lease lost" in log  # the woken worker noticed and stopped writing
    os.kill(stale, 0)  # and it is still alive, ready for the next job


def test_sigterm_puts_the_job_back_with_a_checkpoint_for_another_worker(server, db):
    job_id = submit(server, total_timesteps=20_000, **DQN)
    row = wait_until(lambda: (r := job_row(db, job_id)).status == "running" and r.progress_timesteps > 1500 and r)
    started = time.monotonic()
    os.kill(worker_pid(row), signal.SIGTERM)
    wait_until(lambda: any(e.type == "status" and e.data["status"] == "queued" and e.seq > 2
                           for e in events(db, job_id)), timeout=30)
    assert time.monotonic() - started < 30
    done = wait_until(lambda: (r := job_row(db, job_id)).status == "succeeded" and r, timeout=120)
    assert done.attempts == 2
    stream = assert_clean_stream(db, job_id)
    resumed = [e for e in stream if e.type == "log" and "resumes from checkpoint" in e.data["message"]]
    assert len(resumed) == 1 and int(resumed[0].data["message"].rsplit(" ", 1)[1]) >= 1500


def test_kill_9_serve_and_all_workers_then_restart_recovers_every_job(tmp_path):
    server = start_server(tmp_path, workers=2, **FAST_LEASES)
    ids = [submit(server, total_timesteps=8000, **DQN) for _ in range(3)]
    db = Database(server.database_url)
    wait_until(lambda: sum(job_row(db, j).status == "running" for j in ids) == 2)
    time.sleep(1.0)
    server.kill_all()
    restarted = start_server(tmp_path, workers=2, **FAST_LEASES)
    try:
        wait_until(lambda: all(job_row(db, j).status == "succeeded" for j in ids), timeout=240, interval=0.2)
        for job_id in ids:
            assert_clean_stream(db, job_id)
    finally:
        restarted.stop()
        db.dispose()
    with sqlite3.connect(tmp_path / "rltrain.db") as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def test_fifty_retrying_clients_through_a_restart_create_each_job_exactly_once(tmp_path):
    server = start_server(tmp_path, workers=0)
    returned: list[str] = []
    errors: list[BaseException] = []
    lock = threading.Lock()

    def client_thread(i: int) -> None:
        try:
            with Client(server.url, api_key=OPERATOR_KEY, max_retries=40, timeout=5) as client:
                for k in range(2):
                    job = client.submit(agent="q_learning", env="GridWorld-v0", total_episodes=10, seed=i * 10 + k)
                    with lock:
                        returned.append(job.id)
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=client_thread, args=(i,)) for i in range(50)]
    for t in threads:
        t.start()
    time.sleep(0.3)
    server.kill_all()
    time.sleep(1.0)
    server = server.start()
    try:
        for t in threads:
            t.join(120)
        assert not errors, errors[:3]
        assert len(returned) == 100 and len(set(returned)) == 100
        with Client(server.url, api_key=OPERATOR_KEY) as client:
            stored, cursor = [], None
            while True:
                page = client.list_jobs(limit=500, cursor=cursor)
                stored += [j.id for j in page.data]
                if not (cursor := page.next_cursor):
                    break
        assert sorted(stored) == sorted(returned)  # every 2xx job exists, and exactly once
    finally:
        server.stop()


def test_sigterm_to_serve_exits_0_within_30_s_and_a_separate_worker_takes_over(tmp_path):
    import subprocess
    import sys

    from tests.serving import REPO

    server = start_server(tmp_path, workers=1, **FAST_LEASES)
    job_id = submit(server, total_timesteps=20_000, **DQN)
    db = Database(server.database_url)
    try:
        wait_until(lambda: (r := job_row(db, job_id)).status == "running" and r.progress_timesteps > 1500)
        started = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        assert server.proc.wait(30) == 0 and time.monotonic() - started < 30
        row = job_row(db, job_id)
        assert row.status == "queued"  # handed back at once, not left to a lease expiry
        assert any(e.type == "checkpoint" and e.data["kind"] == "periodic" for e in events(db, job_id))

        # `rltrain worker`, started by hand against the same database, resumes it
        env = {**os.environ, "RLTRAIN_DATABASE_URL": server.database_url, "PYTHONPATH": str(REPO),
               "RLTRAIN_POLL_INTERVAL": "0.1", "RLTRAIN_HEARTBEAT_INTERVAL": "0.2"}
        worker = subprocess.Popen([sys.executable, "-m", "rltrain.cli", "worker", "--concurrency", "1"], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            done = wait_until(lambda: (r := job_row(db, job_id)).status == "succeeded" and r, timeout=120)
            assert done.attempts == 2
            assert any("resumes from checkpoint" in e.data.get("message", "") for e in events(db, job_id)
                       if e.type == "log")
        finally:
            worker.send_signal(signal.SIGTERM)
            assert worker.wait(30) == 0
    finally:
        db.dispose()
        server.log.close()
