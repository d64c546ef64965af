"""The per-minute submission budget lives in the database (jobs/budget.py): every API process of one
service (``RLTRAIN_API_PROCESSES``, replicas sharing one PostgreSQL) counts against the same window."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, insert, select

from rltrain_service.auth import create_key
from rltrain_service.db.models import SUBMISSIONS, utcnow
from rltrain_service.errors import RateLimited
from rltrain_service.jobs.budget import take_submission
from rltrain_service.settings import Settings
from tests.factories import gridworld_spec

API = "/api/v1"
GROUP_JOB = {k: v for k, v in gridworld_spec().items() if k != "seed"}
SWEEP = {"job": {**GROUP_JOB, "eval": {"every_timesteps": 300, "episodes": 2}},
         "space": {"learning_rate": {"type": "choice", "choices": [0.1, 0.5]}},
         "method": "grid", "n_trials": 2, "seeds": [0], "max_concurrent": 1}


def _apps(tmp_path, database_url, count: int, **limits):
    from rltrain_service.api.app import create_app

    # run_sweeps off: what is measured here is the submissions, not the trials a sweep would go on to queue.
    return [create_app(Settings(data_dir=tmp_path, database_url=database_url, run_sweeps=False, **limits))
            for _ in range(count)]


def test_two_api_processes_share_one_budget(tmp_path, database_url, db):
    """Two apps on one database stand for two API processes: each used to allow the whole budget."""
    first, second = _apps(tmp_path, database_url, 2, max_submissions_per_minute=4)
    auth = {"Authorization": f"Bearer {create_key(db, 'erin')[1]}"}
    with TestClient(first, headers=auth) as a, TestClient(second, headers=auth) as b:
        codes = [client.post(f"{API}/jobs", json=gridworld_spec()).status_code for client in (a, b, a, b, a, b)]
        assert codes == [201] * 4 + [429] * 2
        refused = b.post(f"{API}/jobs", json=gridworld_spec())
        assert refused.json()["error"]["code"] == "rate_limited"
        assert 1 <= int(refused.headers["retry-after"]) <= 60
        assert len(a.get(f"{API}/jobs").json()["data"]) == 4


def test_a_group_and_a_sweep_are_one_submission_each(tmp_path, database_url, db):
    (app,) = _apps(tmp_path, database_url, 1, max_submissions_per_minute=3)
    auth = {"Authorization": f"Bearer {create_key(db, 'gail')[1]}"}
    with TestClient(app, headers=auth) as client:
        group = client.post(f"{API}/groups", json={"job": GROUP_JOB, "seeds": [0, 1, 2, 3]})
        assert group.status_code == 201, group.text
        assert client.post(f"{API}/sweeps", json=SWEEP).status_code == 201
        assert client.post(f"{API}/jobs", json=gridworld_spec()).status_code == 201
        assert client.post(f"{API}/groups", json={"job": GROUP_JOB, "seeds": [5]}).status_code == 429
        assert client.post(f"{API}/sweeps", json=SWEEP).status_code == 429


def test_replays_and_refusals_leave_the_budget_alone(tmp_path, database_url, db):
    (app,) = _apps(tmp_path, database_url, 1, max_submissions_per_minute=2, max_active_jobs_per_user=1)
    auth = {"Authorization": f"Bearer {create_key(db, 'hana')[1]}"}
    with TestClient(app, headers=auth) as client:
        once = {"Idempotency-Key": "k1"}
        assert client.post(f"{API}/jobs", json=gridworld_spec(), headers=once).status_code == 201
        assert client.post(f"{API}/jobs", json=gridworld_spec(), headers=once).status_code == 201  # a replay
        # Over the active-job limit: refused, so not counted either.
        assert client.post(f"{API}/jobs", json=gridworld_spec()).json()["error"]["code"] == "rate_limited"
    with db.read() as session:
        assert session.scalar(select(func.count()).select_from(SUBMISSIONS)) == 1


def test_concurrent_submissions_through_several_processes_never_pass_the_budget(tmp_path, database_url, db):
    """16 submissions racing through 4 apps for 5 places give exactly 5 jobs (PostgreSQL: the count and
    the insert take turns per owner)."""
    apps = _apps(tmp_path, database_url, 4, max_submissions_per_minute=5)
    auth = {"Authorization": f"Bearer {create_key(db, 'ines')[1]}"}
    with ExitStack() as stack:
        clients = [stack.enter_context(TestClient(app, headers=auth)) for app in apps]
        for client in clients:
            # Each app's routes built one at a time first (FastAPI builds some lazily, which four apps in
            # one process racing at their first request do not survive; API processes are processes).
            assert client.get(f"{API}/nowhere").status_code == 404
            assert client.post(f"{API}/jobs", json=gridworld_spec(agent="nope")).status_code == 422  # not counted
        with ThreadPoolExecutor(8) as pool:
            codes = list(pool.map(lambda i: clients[i % 4].post(f"{API}/jobs", json=gridworld_spec()).status_code,
                                  range(16)))
        assert sorted(codes) == [201] * 5 + [429] * 11
        assert len(clients[0].get(f"{API}/jobs").json()["data"]) == 5


def test_the_window_slides_and_old_rows_are_pruned(db, monkeypatch):
    from rltrain_service.jobs import budget

    now = utcnow()
    with db.write() as session:
        session.execute(insert(SUBMISSIONS), [{"owner": "jo", "at": now - timedelta(seconds=s)} for s in (90, 61, 50)])
        session.execute(insert(SUBMISSIONS), {"owner": "kim", "at": now - timedelta(seconds=90)})
    monkeypatch.setattr(budget, "_accepted", iter([1, budget.PRUNE_EVERY]))
    with db.write() as session:
        take_submission(session, "jo", 2)  # the 50 s old one and this one: room
    with db.write() as session, pytest.raises(RateLimited) as refused:
        take_submission(session, "jo", 2)
    assert refused.value.headers["Retry-After"] in {"10", "11"}  # when the 50 s old one leaves the window
    with db.read() as session:
        assert session.scalar(select(func.count()).select_from(SUBMISSIONS)) == 5  # nothing pruned yet
    with db.write() as session:
        take_submission(session, "lee", 2)  # the PRUNE_EVERY-th accepted: every expired row goes
    with db.read() as session:
        owners = sorted(session.scalars(select(SUBMISSIONS.c.owner)))
    assert owners == ["jo", "jo", "lee"]
