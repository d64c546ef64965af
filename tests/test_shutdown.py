"""A stop always stops: stalled clients never hold `serve` past its grace period, a second signal stops at
once, and worker processes never outlive the process that started them (kill -9 included)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from rltrain_service.db.engine import Database
from tests.serving import REPO, start_server
from tests.test_chaos import DQN, events, job_row, submit, wait_until

pytestmark = pytest.mark.timeout(180)


def children(pid: int) -> list[int]:
    """The live child processes of ``pid`` (from /proc)."""
    found = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            found += [int(p) for p in f.read().split()]
    return found


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def half_sent_request(port: int) -> socket.socket:
    """A client that declared a 500-byte body, sent 9 bytes of it, and stalls."""
    stalled = socket.create_connection(("127.0.0.1", port))
    stalled.sendall(b"POST /api/v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                    b"Content-Length: 500\r\n\r\n{\"agent\":")
    return stalled


def _running_job(server, db: Database) -> str:
    job_id = submit(server, total_timesteps=200_000, **DQN)
    wait_until(lambda: (r := job_row(db, job_id)).status == "running" and r.progress_timesteps > 1500)
    return job_id


def _assert_requeued_with_a_checkpoint(db: Database, job_id: str) -> None:
    assert job_row(db, job_id).status == "queued"  # handed back, not left to its lease
    assert any(e.type == "checkpoint" and e.data["kind"] == "periodic" for e in events(db, job_id))


def _stop_serve_while_a_client_stalls(tmp_path, grace_seconds: int, stop, *, within: float) -> None:
    """``serve`` (one worker training, a half-sent request open) stopped by ``stop(proc)``: it exits 0
    ``within`` seconds of that, with its job requeued and checkpointed."""
    server = start_server(tmp_path, workers=1, RLTRAIN_SHUTDOWN_GRACE_SECONDS=str(grace_seconds))
    db = Database(server.database_url)
    stalled = half_sent_request(server.port)
    try:
        job_id = _running_job(server, db)
        started = stop(server.proc)
        assert server.proc.wait(25) == 0
        assert time.monotonic() - started < within
        _assert_requeued_with_a_checkpoint(db, job_id)
    finally:
        stalled.close()
        db.dispose()
        server.stop()


def test_a_stalled_client_holds_serve_no_longer_than_its_grace_period(tmp_path):
    def sigterm(proc) -> float:
        started = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        return started

    _stop_serve_while_a_client_stalls(tmp_path, 3, sigterm, within=15)


def test_a_second_signal_stops_serve_at_once_after_the_requeue(tmp_path):
    def sigterm_then_sigint(proc) -> float:
        proc.send_signal(signal.SIGTERM)
        time.sleep(1.0)
        assert proc.poll() is None  # draining: the stalled client has 120 s
        started = time.monotonic()
        proc.send_signal(signal.SIGINT)
        return started

    _stop_serve_while_a_client_stalls(tmp_path, 120, sigterm_then_sigint, within=10)


def test_kill_9_of_serve_ends_its_workers_within_seconds_and_their_jobs_come_back(tmp_path):
    server = start_server(tmp_path, workers=2, RLTRAIN_LEASE_SECONDS="2")
    db = Database(server.database_url)
    try:
        job_id = _running_job(server, db)
        workers = wait_until(lambda: len(w := children(server.proc.pid)) >= 2 and w)
        os.kill(server.proc.pid, signal.SIGKILL)
        server.proc.wait(10)
        wait_until(lambda: not any(alive(w) for w in workers), timeout=10)
        wait_until(lambda: job_row(db, job_id).status == "queued", timeout=10)
    finally:
        db.dispose()
        server.stop()


def test_kill_9_of_rltrain_worker_ends_its_worker_processes(tmp_path):
    from rltrain_service.db.migrate import upgrade_to_head

    url = f"sqlite:///{tmp_path / 'rltrain.db'}"
    upgrade_to_head(url)
    env = {**os.environ, "RLTRAIN_DATABASE_URL": url, "PYTHONPATH": str(REPO), "RLTRAIN_WARM_UP": "false"}
    supervisor = subprocess.Popen([sys.executable, "-m", "rltrain.cli", "worker", "--concurrency", "2"], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        workers = wait_until(lambda: len(w := children(supervisor.pid)) >= 2 and w, timeout=60)
        os.kill(supervisor.pid, signal.SIGKILL)
        supervisor.wait(10)
        wait_until(lambda: not any(alive(w) for w in workers), timeout=10)
    finally:
        try:
            os.killpg(supervisor.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_worker_processes_run_below_the_apis_cpu_priority(tmp_path):
    server = start_server(tmp_path, workers=2)
    try:
        workers = wait_until(lambda: len(w := [p for p in children(server.proc.pid) if _is_worker(p)]) == 2 and w)

        def nice(pid: int) -> int:
            with open(f"/proc/{pid}/stat") as f:
                return int(f.read().rsplit(")", 1)[1].split()[16])

        wait_until(lambda: [nice(w) for w in workers] == [10, 10], timeout=60)  # set as each starts up
        assert nice(server.proc.pid) == 0
        # Each worker's database writes keep the first priority: its one write thread, started before the
        # process lowered its own (worker/write_thread.py); every other thread of it runs at 10.
        for worker in workers:
            threads = [nice(int(task)) for task in os.listdir(f"/proc/{worker}/task")]
            assert sorted(threads).count(0) == 1 and len(threads) > 1, threads
    finally:
        server.stop()


def _is_worker(pid: int) -> bool:
    """A worker process (multiprocessing's spawn entry point), not its resource tracker."""
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        command = f.read()
    return b"spawn_main" in command and b"resource_tracker" not in command


def test_an_unread_checkpoint_download_holds_serve_no_longer_than_its_grace_period(tmp_path):
    import hashlib

    from rltrain_service.db.models import Checkpoint, utcnow
    from rltrain_service.jobs.checkpoint_store import checkpoint_store
    from tests.serving import OPERATOR_KEY

    server = start_server(tmp_path, workers=0, RLTRAIN_SHUTDOWN_GRACE_SECONDS="3")
    db = Database(server.database_url)
    try:
        job_id = submit(server, agent="q_learning", env="GridWorld-v0", total_episodes=5, seed=0)
        payload = os.urandom(64 * 2**20)  # far more than the socket buffers hold
        with db.write() as session:
            session.add(Checkpoint(id="ckpt_big", job_id=job_id, kind="final", timestep=1, episode=1,
                                   eval_return=None, sha256=hashlib.sha256(payload).hexdigest(),
                                   size_bytes=len(payload), created_at=utcnow()))
            checkpoint_store(db).put(session, "ckpt_big", payload)
        reader = socket.create_connection(("127.0.0.1", server.port))
        reader.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        reader.sendall(f"GET /api/v1/jobs/{job_id}/checkpoints/ckpt_big/download HTTP/1.1\r\nHost: x\r\n"
                       f"Authorization: Bearer {OPERATOR_KEY}\r\n\r\n".encode())
        time.sleep(2.0)  # the response is under way; the client reads none of it
        started = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        assert server.proc.wait(25) == 0
        assert time.monotonic() - started < 15
        reader.close()
    finally:
        db.dispose()
        server.stop()
