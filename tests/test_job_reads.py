"""``api/job_reads.py``, GET /jobs/{id} answered before FastAPI's routing, against the route itself (its plain
version): the same status, headers and body bytes for every kind of job and caller, on SQLite and
PostgreSQL; every refusal left to the route; and out of the way where telemetry records requests."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from rltrain_service.api import job_reads
from rltrain_service.api.app import create_app
from rltrain_service.auth import create_key, revoke_key
from rltrain_service.db.engine import Database
from rltrain_service.db.migrate import upgrade_to_head
from rltrain_service.db.models import utcnow
from rltrain_service.settings import Settings
from tests.factories import add_job, job_states, set_columns

API = "/api/v1"
OPERATOR_KEY = "rlt_test-operator-key-of-at-least-32-characters"
VARYING = {"server-timing", "date"}  # the service's own time, the clock


def _jobs(db: Database, owner: str) -> dict[str, str]:
    """One job of ``owner``'s in each state the view tells apart; its id by state."""
    ids = {}
    for seed, (name, values) in enumerate(job_states(utcnow()).items()):
        job = add_job(db, owner=owner, seed=seed)
        if values:
            set_columns(db, job.id, **values)
        ids[name] = job.id
    return ids


def _responses(settings: Settings, requests: list[tuple[str, dict[str, str]]], plain: bool,
               monkeypatch) -> tuple[list[tuple[int, dict[str, str], bytes]], int]:
    """Each request's status, headers (less the varying ones) and body; how many the fast path answered."""
    answered = []
    serialize = job_reads.serialize

    def counted(job):
        answered.append(job["id"])
        return serialize(job)

    monkeypatch.setattr(job_reads, "PLAIN", plain)
    monkeypatch.setattr(job_reads, "serialize", counted)
    with TestClient(create_app(settings)) as client:
        out = []
        for path, headers in requests:
            response = client.get(path, headers=headers)
            assert "server-timing" in response.headers  # the fast path's answers are timed too
            out.append((response.status_code,
                        {k: v for k, v in response.headers.items() if k not in VARYING}, response.content))
    return out, len(answered)


@pytest.mark.parametrize("auth", [True, False], ids=["auth on", "auth off"])
def test_the_fast_path_answers_as_the_route_does(tmp_path, database_url, monkeypatch, auth):
    """Every kind of job, read by its owner's stored key, by the operator key (auth on) or by anyone (auth
    off): the same status, headers and bytes from the fast path as from the route; and it answered them."""
    settings = Settings(data_dir=tmp_path, database_url=database_url, auth=auth, api_key=OPERATOR_KEY)
    db = Database(settings.resolved_database_url())
    if auth:  # each caller reads its own jobs (the operator key's are user operator's)
        alice = create_key(db, "alice")[1]
        callers = {"alice": {"Authorization": f"Bearer {alice}"},
                   "operator": {"Authorization": f"bearer  {OPERATOR_KEY} "}}
    else:
        callers = {"local": {}}  # auth off: every job is the local user's
    requests = [(f"{API}/jobs/{job_id}", headers) for user, headers in callers.items()
                for job_id in _jobs(db, user).values()]
    db.dispose()
    fast, answered = _responses(settings, requests, False, monkeypatch)
    plain, answered_plain = _responses(settings, requests, True, monkeypatch)
    assert answered == len(requests) and answered_plain == 0
    assert fast == plain
    assert all(status == 200 for status, _, _ in fast)
    assert all(headers["content-type"] == "application/json" for _, headers, _ in fast)


def test_every_refusal_is_the_routes_own(tmp_path, database_url, monkeypatch):
    """A missing, malformed, wrong or revoked key, another user's job, an unknown one, a query parameter:
    the fast path answers none of them, and each gets the route's answer."""
    settings = Settings(data_dir=tmp_path, database_url=database_url, api_key=OPERATOR_KEY)
    db = Database(settings.resolved_database_url())
    job = add_job(db, owner="alice")
    alice = create_key(db, "alice")[1]
    bob = create_key(db, "bob")[1]
    revoked_row, revoked = create_key(db, "alice")
    revoke_key(db, revoked_row.id)
    db.dispose()
    path = f"{API}/jobs/{job.id}"
    requests = [
        (path, {}),
        (path, {"Authorization": f"Basic {alice}"}),
        (path, {"Authorization": "Bearer"}),
        (path, {"Authorization": "Bearer rlt_wrong"}),
        (path, {"Authorization": f"Bearer {revoked}"}),
        (path, {"Authorization": f"Bearer {bob}"}),
        (f"{API}/jobs/job_nosuchjob", {"Authorization": f"Bearer {alice}"}),
        (f"{path}?statuz=1", {"Authorization": f"Bearer {alice}"}),
        (path, {"Authorization": f"Bearer {OPERATOR_KEY}"}),  # the operator key is user operator's
    ]
    fast, answered = _responses(settings, requests, False, monkeypatch)
    plain, _ = _responses(settings, requests, True, monkeypatch)
    assert answered == 0
    assert fast == plain
    assert [status for status, _, _ in fast] == [401, 401, 401, 401, 401, 404, 404, 422, 404]


def test_it_steps_aside_where_telemetry_records_requests(tmp_path, monkeypatch):
    settings = Settings(data_dir=tmp_path, auth=False)
    upgrade_to_head(settings.resolved_database_url())
    db = Database(settings.resolved_database_url())
    job = add_job(db)
    db.dispose()
    assert not job_reads.telemetry_configured()  # nothing in the tests configures OpenTelemetry
    monkeypatch.setattr(job_reads, "telemetry_configured", lambda: True)
    [(status, _, body)], answered = _responses(settings, [(f"{API}/jobs/{job.id}", {})], False, monkeypatch)
    assert answered == 0
    assert status == 200 and job.id.encode() in body
