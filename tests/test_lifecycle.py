"""Pause and resume, time limits, idempotent submission, and per-user limits, through the API with real
workers in this process."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from fastapi.testclient import TestClient

from rltrain_service.auth import create_key
from rltrain_service.worker.runner import Worker
from tests.factories import gridworld_spec

API = "/api/v1"
LONG_DQN = {"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 200_000, "seed": 0,
            "hyperparameters": {"learning_starts": 100, "train_freq": 64, "gradient_steps": 4, "hidden_sizes": [32]}}


class BackgroundWorker:
    """A real Worker on a thread, stopped at the end of the test."""

    def __init__(self, settings):
        self.shutdown = threading.Event()
        self.worker = Worker(settings, self.shutdown, name="bg")
        self.thread = threading.Thread(target=self.worker.run, daemon=True)
        self.thread.start()

    def stop(self):
        self.shutdown.set()
        self.thread.join(30)


@pytest.fixture
def worker(settings):
    bg = BackgroundWorker(settings)
    yield bg
    bg.stop()


def wait_for(api, job_id, predicate, timeout=60.0):
    deadline = time.monotonic() + timeout
    while True:
        job = api.get(f"{API}/jobs/{job_id}").json()
        if predicate(job):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.05)


def test_pause_checkpoints_and_resume_continues(api, worker):
    # long enough that the pause (seen at the next heartbeat) lands before the job ends on a fast machine
    job_id = api.post(f"{API}/jobs", json={**LONG_DQN, "total_timesteps": 20_000}).json()["id"]
    wait_for(api, job_id, lambda j: j["status"] == "running" and j["progress"]["timesteps"] > 1000)
    paused = api.post(f"{API}/jobs/{job_id}/pause")
    assert paused.status_code == 202 and paused.json()["pause_requested"]
    job = wait_for(api, job_id, lambda j: j["status"] == "paused", timeout=5)
    at = job["progress"]["timesteps"]
    checkpoints = api.get(f"{API}/jobs/{job_id}/checkpoints").json()["data"]
    assert any(c["kind"] == "periodic" and c["timestep"] == at for c in checkpoints)
    time.sleep(0.5)
    assert api.get(f"{API}/jobs/{job_id}").json()["status"] == "paused"  # nobody picks a paused job up
    assert api.post(f"{API}/jobs/{job_id}/resume").json()["status"] == "queued"
    done = wait_for(api, job_id, lambda j: j["status"] == "succeeded")
    assert done["attempts"] == 2 and done["progress"]["timesteps"] >= 20_000
    steps = [m["timestep"] for m in api.get(f"{API}/jobs/{job_id}/metrics", params={"limit": 5000}).json()["data"]]
    assert min(steps[len(steps) // 2:]) > 0  # the second half of the stream continued, not from zero
    assert api.post(f"{API}/jobs/{job_id}/pause").status_code == 409
    assert api.post(f"{API}/jobs/{job_id}/resume").status_code == 409


def test_pause_resume_and_cancel_a_queued_job(api):
    job_id = api.post(f"{API}/jobs", json=gridworld_spec()).json()["id"]
    assert api.post(f"{API}/jobs/{job_id}/pause").json()["status"] == "paused"
    assert api.post(f"{API}/jobs/{job_id}/resume").json()["status"] == "queued"
    assert api.post(f"{API}/jobs/{job_id}/pause").json()["status"] == "paused"
    assert api.post(f"{API}/jobs/{job_id}/cancel").json()["status"] == "cancelled"
    statuses = [m for m in api.get(f"{API}/jobs", params={"status": "cancelled"}).json()["data"]]
    assert [j["id"] for j in statuses] == [job_id]


def test_time_limit_fails_the_job_with_code_timeout(api, worker):
    job_id = api.post(f"{API}/jobs", json={**LONG_DQN, "time_limit_seconds": 1.0}).json()["id"]
    job = wait_for(api, job_id, lambda j: j["status"] == "failed", timeout=30)
    assert job["error"]["code"] == "timeout" and "time limit" in job["error"]["message"]
    assert 1.0 <= job["running_seconds"] < 5.0


def test_idempotency_key_returns_the_same_job_and_refuses_a_different_body(api):
    headers = {"Idempotency-Key": "abc-123"}
    first = api.post(f"{API}/jobs", json=gridworld_spec(), headers=headers)
    again = api.post(f"{API}/jobs", json=gridworld_spec(), headers=headers)
    assert first.status_code == again.status_code == 201
    assert first.json()["id"] == again.json()["id"] and again.headers["idempotent-replayed"] == "true"
    different = api.post(f"{API}/jobs", json=gridworld_spec(seed=9), headers=headers)
    assert different.status_code == 409 and "Idempotency-Key" in different.json()["error"]["message"]
    assert len(api.get(f"{API}/jobs").json()["data"]) == 1


def test_concurrent_requests_with_one_key_create_one_job(app, api_key):
    def submit(_):
        with TestClient(app, headers={"Authorization": f"Bearer {api_key}"}) as client:
            return client.post(f"{API}/jobs", json=gridworld_spec(), headers={"Idempotency-Key": "same"}).json()["id"]

    with ThreadPoolExecutor(8) as pool:
        ids = set(pool.map(submit, range(16)))
    assert len(ids) == 1


def test_submission_rate_limit_is_per_user(tmp_path, database_url, db):
    from rltrain_service.api.app import create_app
    from rltrain_service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, database_url=database_url, max_submissions_per_minute=5))
    keys = {user: create_key(db, user)[1] for user in ("alice", "bob")}
    with TestClient(app, headers={"Authorization": f"Bearer {keys['alice']}"}) as alice, \
            TestClient(app, headers={"Authorization": f"Bearer {keys['bob']}"}) as bob:
        codes = [alice.post(f"{API}/jobs", json=gridworld_spec()).status_code for _ in range(8)]
        assert codes == [201] * 5 + [429] * 3
        limited = alice.post(f"{API}/jobs", json=gridworld_spec())
        assert limited.json()["error"]["code"] == "rate_limited" and int(limited.headers["retry-after"]) >= 1
        assert [bob.post(f"{API}/jobs", json=gridworld_spec()).status_code for _ in range(5)] == [201] * 5
        assert len(alice.get(f"{API}/jobs").json()["data"]) == 5


def test_active_job_and_resource_limits(tmp_path, database_url, db):
    from rltrain_service.api.app import create_app
    from rltrain_service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, database_url=database_url, max_active_jobs_per_user=2,
                              max_job_memory_bytes=440 * 2**20, max_network_parameters=50_000,
                              max_eval_episodes=5))
    key = create_key(db, "dave")[1]
    with TestClient(app, headers={"Authorization": f"Bearer {key}"}) as dave:
        big_buffer = dave.post(f"{API}/jobs", json={**LONG_DQN, "hyperparameters": {"buffer_size": 1_000_000}})
        assert big_buffer.status_code == 422 and "hyperparameters.buffer_size" in big_buffer.json()["error"]["message"]
        big_net = dave.post(f"{API}/jobs", json={**LONG_DQN, "hyperparameters": {"hidden_sizes": [512, 512],
                                                                                "buffer_size": 1000}})
        assert big_net.status_code == 422 and "hidden_sizes" in big_net.json()["error"]["message"]
        evals = dave.post(f"{API}/jobs", json=gridworld_spec(eval={"every_timesteps": 100, "episodes": 6}))
        assert evals.status_code == 422 and "eval.episodes" in evals.json()["error"]["message"]
        small = gridworld_spec(eval={"every_timesteps": 100, "episodes": 2})
        assert [dave.post(f"{API}/jobs", json=small).status_code for _ in range(3)] == [201, 201, 429]


def test_concurrent_submissions_never_pass_the_active_job_limit(db, settings):
    """The count and the insert are one transaction: 16 submissions racing for 3 free places give exactly
    3 jobs (the count used to be read before the write, so racing submissions all saw room)."""
    from rltrain_service.errors import RateLimited
    from rltrain_service.jobs import store
    from rltrain_service.jobs.resolve import resolve_job
    from rltrain_service.spec import JobCreate

    request = JobCreate.model_validate(gridworld_spec())
    resolved = resolve_job(request, settings)
    start = threading.Barrier(16)

    def submit(_: int) -> str:
        start.wait()
        try:
            store.create_job(db, request, resolved, owner="erin", max_active=3)
            return "created"
        except RateLimited:
            return "limited"

    with ThreadPoolExecutor(16) as pool:
        outcomes = list(pool.map(submit, range(16)))
    assert outcomes.count("created") == 3 and outcomes.count("limited") == 13
    with db.read() as session:
        assert store.active_jobs(session, "erin") == 3
