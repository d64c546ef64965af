"""Hardening (issue 10): auth edges, budgets, start-up checks, file modes, the predict cache, corrupt
checkpoints, and jobs whose worker is gone."""

from __future__ import annotations

import os
import stat
import threading
import time
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from sqlalchemy import select, update
from starlette.websockets import WebSocketDisconnect

from rltrain_service.auth import create_key, revoke_key
from rltrain_service.db.engine import Database
from rltrain_service.db.models import Checkpoint, CheckpointBlob, Event, Job, utcnow
from rltrain_service.jobs.queue import claim_next_job, requeue_expired_leases
from rltrain_service.jobs.views import job_public
from rltrain_service.settings import Settings
from tests.factories import add_job, gridworld_spec

API = "/api/v1"


# --- auth -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("user", ["operator", "local", "Operator"])
def test_reserved_user_names_are_refused(db, user):
    with pytest.raises(ValueError, match="reserved"):
        create_key(db, user)


def test_a_short_operator_key_is_refused_at_start(tmp_path):
    with pytest.raises(ValidationError, match="at least 32 characters"):
        Settings(data_dir=tmp_path, api_key="x")
    assert Settings(data_dir=tmp_path, api_key="k" * 32).api_key == "k" * 32


def test_revoking_a_key_closes_its_open_sockets_within_two_seconds(app, api, db, api_key):
    job_id = api.post(f"{API}/jobs", json=gridworld_spec()).json()["id"]  # queued: the socket stays open
    key_id = db_key_id(db, api_key)
    with api.websocket_connect(f"{API}/jobs/{job_id}/events",
                               headers={"Authorization": f"Bearer {api_key}"}) as ws:
        assert ws.receive_json()["type"] == "status"
        revoked_at = time.monotonic()
        revoke_key(db, key_id)
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4401 and "revoked" in closed.value.reason
        assert time.monotonic() - revoked_at < 2.5


def db_key_id(db: Database, secret: str) -> str:
    from rltrain_service.auth import hash_key
    from rltrain_service.db.models import ApiKey

    with db.read() as session:
        return session.scalar(select(ApiKey.id).where(ApiKey.key_hash == hash_key(secret)))


# --- budgets and start-up checks --------------------------------------------------------------------

def test_only_accepted_submissions_count_against_the_per_minute_budget(tmp_path, database_url, db):
    from rltrain_service.api.app import create_app

    app = create_app(Settings(data_dir=tmp_path, database_url=database_url, max_submissions_per_minute=3))
    key = create_key(db, "erin")[1]
    with TestClient(app, headers={"Authorization": f"Bearer {key}"}) as erin:
        invalid = [erin.post(f"{API}/jobs", json=gridworld_spec(agent="nope")).status_code for _ in range(5)]
        assert invalid == [422] * 5
        assert [erin.post(f"{API}/jobs", json=gridworld_spec()).status_code for _ in range(4)] == [201] * 3 + [429]


@pytest.mark.parametrize("lease, heartbeat", [(0.3, 0.5), (1.0, 0.5), (0.5, 0.2)])
def test_a_lease_shorter_than_a_few_heartbeats_is_refused(tmp_path, lease, heartbeat):
    with pytest.raises(ValidationError, match="lease_seconds"):
        Settings(data_dir=tmp_path, lease_seconds=lease, heartbeat_interval=heartbeat)


# --- files ------------------------------------------------------------------------------------------

def test_the_data_dir_and_database_files_are_private(tmp_path):
    from rltrain_service.db.migrate import upgrade_to_head

    data_dir = tmp_path / "fresh" / "data"
    settings = Settings(data_dir=data_dir)
    upgrade_to_head(settings.resolved_database_url())
    db = Database(settings.resolved_database_url())
    try:
        add_job(db)  # a write, so -wal and -shm exist
        assert stat.S_IMODE(data_dir.stat().st_mode) == 0o700
        files = sorted(p.name for p in data_dir.iterdir() if p.is_file())
        assert {"rltrain.db", "rltrain.db-wal", "rltrain.db-shm"} <= set(files)
        for name in files:
            assert stat.S_IMODE((data_dir / name).stat().st_mode) == 0o600, name
    finally:
        db.dispose()


# --- jobs whose worker is gone ----------------------------------------------------------------------

def _claimed_and_abandoned(db: Database, settings: Settings, *, seconds_ago: float) -> str:
    job = add_job(db, owner="alice")
    claim = claim_next_job(db, "gone-worker", settings.lease_seconds)
    assert claim is not None and claim.job_id == job.id
    with db.write() as session:
        session.execute(update(Job).where(Job.id == job.id).values(
            heartbeat_at=utcnow() - timedelta(seconds=seconds_ago)))
    return job.id


def test_a_running_job_whose_worker_stopped_heartbeating_is_shown_stale(api, db, settings):
    job_id = _claimed_and_abandoned(db, settings, seconds_ago=10)
    shown = api.get(f"{API}/jobs/{job_id}").json()
    assert shown["status"] == "running" and shown["stale_since"] is not None
    fresh = _claimed_and_abandoned(db, settings, seconds_ago=0)
    assert api.get(f"{API}/jobs/{fresh}").json()["stale_since"] is None


def test_cancelling_a_job_whose_worker_is_gone_ends_it_at_once(api, db, settings):
    job_id = _claimed_and_abandoned(db, settings, seconds_ago=10)
    reply = api.post(f"{API}/jobs/{job_id}/cancel").json()
    assert reply["status"] == "cancelled"
    assert claim_next_job(db, "next-worker", settings.lease_seconds) is None


def test_an_expired_lease_with_a_cancel_request_ends_cancelled_not_queued(db, settings):
    job = add_job(db)
    claim = claim_next_job(db, "w", settings.lease_seconds)
    assert claim is not None
    with db.write() as session:
        session.execute(update(Job).where(Job.id == job.id).values(
            cancel_requested=True, lease_expires_at=utcnow() - timedelta(seconds=1)))
    assert requeue_expired_leases(db, settings.max_attempts) == [job.id]
    with db.read() as session:
        assert session.get(Job, job.pk).status == "cancelled"


# --- checkpoints: the predict cache and corrupt ones ------------------------------------------------

@pytest.fixture
def finished_job(api, run_queue):
    job_id = api.post(f"{API}/jobs", json=gridworld_spec(
        total_episodes=400, eval={"every_timesteps": 200, "episodes": 2},
        checkpoint={"every_timesteps": 300, "keep_last": 3})).json()["id"]
    run_queue()
    assert api.get(f"{API}/jobs/{job_id}").json()["status"] == "succeeded"
    return job_id


def _corrupt(db: Database, checkpoint_id: str) -> None:
    with db.write() as session:
        blob = session.get(CheckpointBlob, checkpoint_id)
        blob.payload = blob.payload[:-4] + b"XXXX"


def test_best_and_latest_fall_back_to_the_newest_intact_checkpoint_of_their_kind(api, db, finished_job, caplog):
    checkpoints = api.get(f"{API}/jobs/{finished_job}/checkpoints").json()["data"]
    latest = api.get(f"{API}/jobs/{finished_job}/checkpoints/latest/download")
    best = api.get(f"{API}/jobs/{finished_job}/checkpoints/best/download")
    _corrupt(db, latest.headers["x-checkpoint-id"])
    _corrupt(db, best.headers["x-checkpoint-id"])
    by_time = sorted(checkpoints, key=lambda c: c["timestep"], reverse=True)
    second_latest = next(c["id"] for c in by_time if c["id"] != latest.headers["x-checkpoint-id"])
    with caplog.at_level("WARNING", logger="rltrain.api"):
        again = api.get(f"{API}/jobs/{finished_job}/checkpoints/latest/download")
    assert again.status_code == 200 and again.headers["x-checkpoint-id"] == second_latest
    assert latest.headers["x-checkpoint-id"] in caplog.text and "corrupt" in caplog.text
    fallback_best = api.get(f"{API}/jobs/{finished_job}/checkpoints/best/download")
    assert fallback_best.status_code == 200
    assert fallback_best.headers["x-checkpoint-id"] not in (best.headers["x-checkpoint-id"],
                                                            latest.headers["x-checkpoint-id"])
    for path, body in (("/policy", None), ("/predict", {"observations": [0]})):
        reply = api.get(f"{API}/jobs/{finished_job}{path}") if body is None else \
            api.post(f"{API}/jobs/{finished_job}{path}", json=body)
        assert reply.status_code == 200, reply.text
        assert reply.json()["checkpoint_id"] not in (best.headers["x-checkpoint-id"],)
    # Asked for by id, a corrupt checkpoint is still a 409 naming it.
    direct = api.get(f"{API}/jobs/{finished_job}/checkpoints/{latest.headers['x-checkpoint-id']}/download")
    assert direct.status_code == 409 and "corrupt" in direct.json()["error"]["message"]
    for c in checkpoints:
        _corrupt(db, c["id"])
    none_left = api.get(f"{API}/jobs/{finished_job}/checkpoints/latest/download")
    assert none_left.status_code == 409
    assert f"none of the job's {len(checkpoints)} checkpoints is intact" in none_left.json()["error"]["message"]


def test_a_resume_with_every_checkpoint_corrupt_records_that_it_started_over(db, settings):
    from rltrain_service.worker.runner import Worker

    job = add_job(db, total_episodes=20_000, checkpoint={"every_timesteps": 300, "keep_last": 2})
    shutdown = threading.Event()
    worker = Worker(settings, shutdown, name="w")
    thread = threading.Thread(target=worker.run_one)
    thread.start()
    deadline = time.monotonic() + 30
    while True:
        with db.read() as session:
            if session.scalar(select(Checkpoint.id).where(Checkpoint.job_id == job.id)):
                break
        assert time.monotonic() < deadline
        time.sleep(0.01)
    shutdown.set()
    thread.join(30)
    worker.db.dispose()
    with db.read() as session:
        ids = list(session.scalars(select(Checkpoint.id).where(Checkpoint.job_id == job.id)))
    for checkpoint_id in ids:
        _corrupt(db, checkpoint_id)
    resumer = Worker(settings, name="r")
    assert resumer.run_one()
    resumer.db.dispose()
    with db.read() as session:
        events = list(session.scalars(select(Event).where(Event.job_id == job.id).order_by(Event.seq)))
    logs = [e.data for e in events if e.type == "log"]
    assert any(d["level"] == "warning" and f"all {len(ids)} of its checkpoints are corrupt" in d["message"]
               and "starts over from timestep 0" in d["message"] for d in logs), logs
    with db.read() as session:
        shown = job_public(session.scalar(select(Job).where(Job.id == job.id)), settings.stale_after_seconds)
    assert shown["last_resume"] == {"attempt": 2, "checkpoint_id": None, "timestep": 0,
                                    "corrupt_skipped": len(ids), "started_over": True}


def test_the_predict_cache_holds_policies_by_checkpoint_id_within_its_byte_budget():
    from rltrain_service.api.policy_cache import PolicyCache

    loads: list[str] = []

    def loader(checkpoint_id: str) -> tuple[object, int]:
        loads.append(checkpoint_id)
        return object(), 1000

    cache = PolicyCache(max_bytes=3500)
    for i in range(32):
        cache.get(f"ckpt_{i}", loader)
        assert cache.bytes <= 3500
    assert len(cache) == 3 and cache.bytes == 3000
    cache.get("ckpt_31", loader)  # the newest is still there
    assert loads.count("ckpt_31") == 1
    cache.get("ckpt_0", loader)  # long evicted: loaded again
    assert loads.count("ckpt_0") == 2
    too_big = PolicyCache(max_bytes=500)
    too_big.get("ckpt_x", loader)  # larger than the whole budget: served, never kept
    assert len(too_big) == 0 and too_big.bytes == 0


def test_predict_reads_a_cached_policy_without_fetching_its_bytes_again(api, db, finished_job, monkeypatch):
    from rltrain_service.jobs import checkpoint_store

    first = api.post(f"{API}/jobs/{finished_job}/predict", json={"observations": [0, 1]})
    assert first.status_code == 200
    fetched: list[str] = []
    original = checkpoint_store.DatabaseCheckpointStore.fetch

    def counting(self, checkpoint_id):
        fetched.append(checkpoint_id)
        return original(self, checkpoint_id)

    monkeypatch.setattr(checkpoint_store.DatabaseCheckpointStore, "fetch", counting)
    again = api.post(f"{API}/jobs/{finished_job}/predict", json={"observations": [0, 1]})
    assert again.json() == first.json() and fetched == []


def test_the_api_stays_within_its_predict_cache_budget_over_many_checkpoints(tmp_path):
    """A real serve: 24 distinct ~2 MB checkpoints predicted, the cache budget 8 MB; the API's resident
    memory grows by far less than the checkpoints' total."""
    import httpx

    from tests.serving import AUTH, Server, free_port

    server = Server(tmp_path, free_port(), workers=0, extra_env={"RLTRAIN_PREDICT_CACHE_BYTES": str(8 * 2**20)})
    server.start()
    try:
        db = Database(server.database_url)
        job = add_job(db, owner="operator", agent="dqn", env="CartPole-v1", total_timesteps=1000,
                      hyperparameters={"hidden_sizes": [512, 512], "buffer_size": 1000})
        _store_fake_checkpoints(db, job.id, count=24)
        with httpx.Client(base_url=server.url, headers=AUTH, timeout=30) as client:
            def rss() -> int:
                return _rss_bytes(server.proc.pid)

            ids = [c["id"] for c in client.get(f"{API}/jobs/{job.id}/checkpoints").json()["data"]]
            client.post(f"{API}/jobs/{job.id}/predict", json={"observations": [[0, 0, 0, 0]], "checkpoint": ids[0]})
            before = rss()
            total = 0
            for checkpoint_id in ids:
                reply = client.post(f"{API}/jobs/{job.id}/predict",
                                    json={"observations": [[0.1, 0, 0, 0]], "checkpoint": checkpoint_id})
                assert reply.status_code == 200, reply.text
                total += 2 * 2**20
            grown = rss() - before
        db.dispose()
        assert grown < total / 2, (grown, total)
    finally:
        server.stop()


def _rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


def _store_fake_checkpoints(db: Database, job_id: str, count: int) -> None:
    """``count`` real, distinct DQN checkpoints (512x512 networks, ~2 MB each) stored as a worker would."""
    import numpy as np

    from rltrain.checkpoint import write_checkpoint
    from rltrain_service.agents.trainer import build_agent, checkpoint_metadata
    from rltrain_service.jobs.checkpoint_store import checkpoint_store
    from rltrain_service.jobs.queue import NewCheckpoint, save_checkpoint
    from rltrain_service.spec import JobSpec

    with db.read() as session:
        spec = JobSpec.model_validate(session.scalar(select(Job.spec).where(Job.id == job_id)))
    agent = build_agent(spec)
    claim = claim_next_job(db, "fake", 600)
    assert claim is not None
    for i in range(count):
        tensors, policy_spec = agent.policy_tensors()
        tensors = {k: v + np.float32(i * 1e-3) for k, v in tensors.items()}
        metadata = checkpoint_metadata(spec, policy_spec, i, i, "final", None)
        save_checkpoint(db, checkpoint_store(db), claim, NewCheckpoint(
            "final", i, i, None, write_checkpoint(tensors, metadata), 100))


# --- secrets ----------------------------------------------------------------------------------------

POSTGRES_ONLY = pytest.mark.parametrize("database_url", [pytest.param("postgres", marks=pytest.mark.postgres)],
                                        indirect=True)


@POSTGRES_ONLY
@pytest.mark.parametrize("command", [["worker", "--concurrency", "1"], ["serve", "--workers", "0", "--port", "0"]])
def test_the_database_password_never_appears_in_the_banner_or_the_log(database_url, tmp_path, command):
    import subprocess
    import sys

    from sqlalchemy.engine import make_url

    from tests.serving import REPO

    password = "s3cret-Pa55word"
    url = make_url(database_url).set(password=password).render_as_string(hide_password=False)
    env = {**os.environ, "RLTRAIN_DATABASE_URL": url, "PYTHONPATH": str(REPO), "RLTRAIN_WARM_UP": "false",
           "RLTRAIN_DATA_DIR": str(tmp_path)}
    proc = subprocess.Popen([sys.executable, "-m", "rltrain.cli", *command], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "rltrain:" in line and ("worker(s)" in line or "API on" in line):
                break
        else:
            raise AssertionError("no banner:\n" + "".join(lines))
        assert "***" in lines[-1]
    finally:
        proc.terminate()
        rest = proc.communicate(timeout=30)[0]
    assert password not in "".join(lines) + rest


def test_cli_status_says_when_a_jobs_worker_is_gone_and_where_it_resumed(tmp_path):
    import subprocess
    import sys

    from tests.serving import OPERATOR_KEY, REPO, Server, free_port

    server = Server(tmp_path, free_port(), workers=0, extra_env={}).start()
    db = Database(server.database_url)
    try:
        job = add_job(db, owner="operator")
        claim = claim_next_job(db, "gone-worker", 30)
        assert claim is not None
        with db.write() as session:
            session.execute(update(Job).where(Job.id == job.id).values(
                heartbeat_at=utcnow() - timedelta(seconds=60),
                last_resume={"attempt": 2, "checkpoint_id": None, "timestep": 0, "corrupt_skipped": 3,
                             "started_over": True}))
        env = {**os.environ, "RLTRAIN_API_URL": server.url, "RLTRAIN_API_KEY": OPERATOR_KEY, "COLUMNS": "200",
               "PYTHONPATH": str(REPO)}
        shown = subprocess.run([sys.executable, "-m", "rltrain.cli", "status", job.id], env=env,
                               capture_output=True, text=True, timeout=60)
        assert shown.returncode == 0, shown.stderr
        assert "has not heartbeated since" in shown.stdout
        assert "attempt 2 started over from timestep 0, 3 corrupt checkpoint(s) skipped" in shown.stdout
    finally:
        db.dispose()
        server.stop()
