"""A job's history as clients read it: the events socket's edges (``after`` at, past or outside the end),
the stored events over HTTP, and a resumed job's history reading as one run."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from sqlalchemy import select
from starlette.websockets import WebSocketDisconnect

from rltrain_service.db.models import Event, Job
from rltrain_service.jobs.checkpoint_store import checkpoint_store
from rltrain_service.jobs.queue import claim_next_job, requeue_expired_leases
from rltrain_service.jobs.series import downsample
from rltrain_service.worker.attempt import run_attempt
from rltrain_service.worker.runner import Worker
from tests.factories import gridworld_spec

API = "/api/v1"


@pytest.fixture
def finished_job(api, run_queue) -> dict:
    job_id = api.post(f"{API}/jobs", json=gridworld_spec(total_episodes=20)).json()["id"]
    run_queue()
    job = api.get(f"{API}/jobs/{job_id}").json()
    assert job["status"] == "succeeded"
    return job


def _last_seq(db, job_id: str) -> int:
    with db.read() as session:
        return session.scalar(select(Job.last_seq).where(Job.id == job_id))


def test_a_finished_jobs_socket_with_after_at_its_end_closes_1000_at_once(api, db, finished_job):
    last = _last_seq(db, finished_job["id"])
    started = time.monotonic()
    with api.websocket_connect(f"{API}/jobs/{finished_job['id']}/events?after={last}") as ws, \
            pytest.raises(WebSocketDisconnect) as closed:
        ws.receive_json()
    assert closed.value.code == 1000 and time.monotonic() - started < 5
    # one before the end: the terminal event, then the close
    with api.websocket_connect(f"{API}/jobs/{finished_job['id']}/events?after={last - 1}") as ws:
        event = ws.receive_json()
        assert (event["seq"], event["data"]["status"]) == (last, "succeeded")
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 1000


@pytest.mark.parametrize("after", ["-1", "abc", str(2**63), "1.5"])
def test_a_bad_after_closes_4400_with_a_reason(api, finished_job, after):
    with api.websocket_connect(f"{API}/jobs/{finished_job['id']}/events?after={after}") as ws, \
            pytest.raises(WebSocketDisconnect) as closed:
        ws.receive_json()
    assert closed.value.code == 4400 and "after" in closed.value.reason


def test_an_after_past_the_jobs_last_event_closes_4400_naming_the_last_seq(api, db, finished_job):
    last = _last_seq(db, finished_job["id"])
    with api.websocket_connect(f"{API}/jobs/{finished_job['id']}/events?after={last + 5}") as ws, \
            pytest.raises(WebSocketDisconnect) as closed:
        ws.receive_json()
    assert closed.value.code == 4400 and f"seq {last}" in closed.value.reason


def test_stored_events_over_http_are_the_sockets_messages(api, finished_job):
    job_id = finished_job["id"]
    with api.websocket_connect(f"{API}/jobs/{job_id}/events?after=0") as ws:
        streamed = []
        while not streamed or not (streamed[-1]["type"] == "status" and streamed[-1]["data"]["status"] == "succeeded"):
            streamed.append(ws.receive_json())
    page = api.get(f"{API}/jobs/{job_id}/events", params={"limit": 7}).json()
    pages = page["data"]
    while page["next_after"] is not None:
        page = api.get(f"{API}/jobs/{job_id}/events", params={"after": page["next_after"], "limit": 7}).json()
        pages += page["data"]
    assert pages == streamed


def test_a_resumed_jobs_history_reads_as_one_run(api, db, settings):
    """A worker dies after its last checkpoint (simulated: its lease expires mid-job); the next attempt
    resumes from that checkpoint. The metrics the lost attempt wrote past it are superseded: /metrics and
    the socket's replay leave them out (timesteps never go backwards per kind), and a flag shows them."""
    job_id = api.post(f"{API}/jobs", json=gridworld_spec(
        total_episodes=20_000, checkpoint={"every_timesteps": 5000, "keep_last": 2},
        eval={"every_timesteps": 1000, "episodes": 2})).json()["id"]
    store = checkpoint_store(db)
    fast = settings.model_copy(update={"lease_seconds": 0.5, "heartbeat_interval": 0.1})
    claim = claim_next_job(db, "lost-worker", fast.lease_seconds)
    shutdown = threading.Event()
    progress = threading.Thread(target=run_attempt, args=(db, store, fast, claim, shutdown))

    # The first attempt trains until some metrics lie past a periodic checkpoint, then "dies": its lease is
    # taken in the same write transaction that sees those metrics (so no checkpoint can slip in between),
    # and its later writes are fenced off by LeaseLost.
    progress.start()
    deadline = time.monotonic() + 60
    while True:
        with db.write() as session:
            # The job's row first, locked: every write of the attempt (a checkpoint included) updates it,
            # so on PostgreSQL too none can commit between this read and the lease being taken.
            row = session.scalars(select(Job).where(Job.id == job_id).with_for_update()).one()
            checkpoints = session.scalars(select(Event.seq).where(Event.job_id == job_id,
                                                                   Event.type == "checkpoint")).all()
            if checkpoints and row.last_seq > max(checkpoints) + 20:
                row.lease_token = "stolen"
                break
        assert time.monotonic() < deadline, "the first attempt never got past a checkpoint"
        time.sleep(0.005)
    progress.join(30)
    with db.write() as session:
        row = session.scalar(select(Job).where(Job.id == job_id))
        row.lease_token, row.lease_expires_at = "expired", row.created_at
    assert requeue_expired_leases(db, settings.max_attempts) == [job_id]
    worker = Worker(settings, name="second")
    assert worker.run_one()
    worker.db.dispose()

    job = api.get(f"{API}/jobs/{job_id}").json()
    assert job["status"] == "succeeded" and job["attempts"] == 2
    default = _all_metrics(api, job_id, False)
    everything = _all_metrics(api, job_id, True)
    hidden = [m for m in everything if m.get("superseded")]
    assert hidden, "the lost attempt wrote metrics past its checkpoint; they should be marked"
    assert len(everything) == len(default) + len(hidden)
    for kind in ("episode", "eval", "train"):
        steps = [m["timestep"] for m in default if m["kind"] == kind]
        assert steps == sorted(steps), f"{kind} timesteps run backwards"
    episodes = [m["episode"] for m in default if m["kind"] == "episode"]
    assert episodes == list(range(1, 20_001))  # one run: every episode once
    # The charts' series (metric_chunks, written with the events) left out what the resume superseded.
    for kind, metric in (("episode", "return"), ("eval", "eval_return_mean")):
        points = [m for m in default if m["kind"] == kind and metric in m["values"]]
        want = downsample(np.array([m["timestep"] for m in points]),
                          np.array([float(m["values"][metric]) for m in points]), 2000)
        body = api.get(f"{API}/jobs/{job_id}/series", params={"kind": kind, "metric": metric}).json()
        assert body["points"] == len(points) and body["timestep"] == want.timestep
        assert body["min"] == want.min and body["max"] == want.max
    with api.websocket_connect(f"{API}/jobs/{job_id}/events?after=0") as ws:
        replay = []
        while not replay or replay[-1]["type"] != "status" or replay[-1]["data"]["status"] != "succeeded":
            replay.append(ws.receive_json())
    replayed = [e["data"]["seq"] for e in replay if e["type"] == "metric"]
    assert replayed == [m["seq"] for m in default]
    logs = [e["data"] for e in replay if e["type"] == "log"]
    assert any("resumes from checkpoint" in log["message"] and log["superseded_metrics"] == len(hidden)
               for log in logs), logs


def _all_metrics(api, job_id: str, include_superseded: bool) -> list[dict]:
    out, after = [], 0
    while True:
        page = api.get(f"{API}/jobs/{job_id}/metrics", params={
            "after": after, "limit": 5000, "include_superseded": include_superseded}).json()
        out += page["data"]
        if page["next_after"] is None:
            return out
        after = page["next_after"]
